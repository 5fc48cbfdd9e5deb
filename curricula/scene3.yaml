# Paper §5.1 / Table 2, scene 3: a 1000 m × 1000 m real-like lunar terrain; goal 200 m
# away; T = 3000; α_s = 1. Uses the real LOLA 5 m/px Shoemaker tile when it is given
# or cached (`lunar-demo terrain fetch shoemaker`), resampled to rover scale with
# procedural small craters, roughness and rocks added; otherwise a procedural map with
# similar statistics (slope mean ≈ 5°, a few large craters), labelled as procedural.
description: "Scene 3: 1 km real-like lunar terrain, goal 200 m away (paper §5.1)"
goal_distance_m: 200.0
max_steps: 3000
reward:
  alpha_s: 1.0
terrain:
  source: dem
  dem_path: Shoemaker_final_adj_5mpp_surf.tif
  dem_fallback: true
  size_m: 1000.0
  cell_m: 0.5
  fbm_amplitude_m: 0.04
  fbm_max_wavelength_m: 100.0
  relief_amplitude_m: 3.0
  relief_wavelength_m: 500.0
  craters: {density_scale: 0.6, d_min: 4.0, d_max: 250.0}
  rocks: {density_scale: 1.0, d_min: 0.5, d_max: 2.0}
small:
  goal_distance_m: 18.0
  max_steps: 150
  terrain:
    source: procedural
    size_m: 48.0
    cell_m: 0.25
    relief_amplitude_m: 0.4
    relief_wavelength_m: 40.0
    craters: {d_min: 2.0, d_max: 12.0}
