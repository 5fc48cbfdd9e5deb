# Paper §5.1 / Table 2, scene 2: a 200 m × 200 m complex terrain (craters, rocks);
# goal 50 m away; T = 300; α_s = 1.
description: "Scene 2: 200 m cratered, rocky terrain, goal 50 m away (paper §5.1)"
goal_distance_m: 50.0
max_steps: 300
reward:
  alpha_s: 1.0
terrain:
  size_m: 200.0
  cell_m: 0.25
  fbm_amplitude_m: 0.03
  fbm_max_wavelength_m: 50.0
  relief_amplitude_m: 0.5
  relief_wavelength_m: 80.0
  craters: {density_scale: 1.0, d_min: 2.0, d_max: 40.0}
  rocks: {density_scale: 1.0, d_min: 0.25, d_max: 1.5}
small:
  goal_distance_m: 15.0
  max_steps: 120
  terrain:
    size_m: 40.0
    craters: {d_max: 10.0}
