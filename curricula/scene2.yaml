# Paper §5.1 / Table 2, scene 2: a 200 m × 200 m complex terrain (craters, rocks);
# goal 50 m away; T = 300; α_s = 1.
# The paper's terrain is a scaled-down Chang'e-2 DEM, smooth at rover scale between its
# craters. At the full Trask equilibrium density with craters up to 30 % degraded
# (the defaults) this map had slope p95 26° and even A* with the whole map reached only
# 70 % of 50 m goals (a straight-line driver 35 %). Half that density, with craters up
# to 90 % degraded as most small lunar craters are (Mahanti et al. 2018), gives slope
# mean 4.6°, p90 8.3°, p95 16.6°: A* 95 %, a straight-line driver 60 % (20 goals each,
# physics mode), so hazards must be seen and avoided but the scene is passable.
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
  craters: {density_scale: 0.5, d_min: 2.0, d_max: 40.0, degradation_max: 0.9}
  rocks: {density_scale: 1.0, d_min: 0.25, d_max: 1.5}
small:
  goal_distance_m: 15.0
  max_steps: 120
  terrain:
    size_m: 40.0
    craters: {d_max: 10.0}
