# Paper §5.3 / Figure 10, test1: smooth mare plain with sparse craters. Start and goal more than 500 m apart; T = 3000; α_s = 1.
description: "test1: smooth mare plain with sparse craters (paper Figure 10 style), goal 520 m away"
goal_distance_m: 520.0
max_steps: 3000
reward:
  alpha_s: 1.0
terrain:
  size_m: 1200.0
  cell_m: 0.5
  fbm_amplitude_m: 0.02
  relief_amplitude_m: 1.5
  relief_wavelength_m: 500.0
  craters: {density_scale: 0.4, d_min: 4.0, d_max: 150.0}
  rocks: {density_scale: 0.5, d_min: 0.5, d_max: 1.5}
small:
  goal_distance_m: 18.0
  max_steps: 150
  terrain:
    size_m: 48.0
    cell_m: 0.25
    relief_amplitude_m: 0.4
    relief_wavelength_m: 40.0
    craters: {d_min: 2.0, d_max: 10.0}
