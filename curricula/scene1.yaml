# Paper §5.1 / Table 2, scene 1: a 50 m × 50 m very flat area; start within 5 m of the
# origin, goal 20 m away; T = 100; α_s = 0.5.
description: "Scene 1: 50 m flat plain, goal 20 m away (paper §5.1)"
goal_distance_m: 20.0
max_steps: 100
reward:
  alpha_s: 0.5
terrain:
  size_m: 50.0
  cell_m: 0.25
  fbm_amplitude_m: 0.01
  fbm_max_wavelength_m: 20.0
  craters: {density_scale: 0.0}
  rocks: {density_scale: 0.0}
small:
  goal_distance_m: 12.0
  max_steps: 80
  terrain: {size_m: 32.0}
