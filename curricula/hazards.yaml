# Hazard course, between scene1 and scene2 (not in the paper): a gentle plain (scene1's,
# with a little more fBm) with isolated fresh craters (D 2-6 m, walls up to about 35°,
# past the 20° attitude limit) and rocks placed on and near a 25 m start-goal line.
# Each seed pair holds one layout and its mirror image, the line's heading is random,
# and each reset drives it one way or the other, so hazards lie left and right in equal
# measure. A rover that heads straight for the goal meets a hazard on most maps; one
# that swerves arrives. T = 150 (30 m at full speed) leaves room for the detours;
# α_s = 1 as scene2.
description: "Hazards: fresh craters and rocks on a 25 m start-goal line (between scene1 and scene2)"
task: line
goal_distance_m: 25.0
start_radius_m: 1.0
max_steps: 150
reward:
  alpha_s: 1.0
terrain:
  size_m: 50.0
  cell_m: 0.25
  fbm_amplitude_m: 0.02
  fbm_max_wavelength_m: 20.0
  craters: {density_scale: 0.0}
  rocks: {density_scale: 0.0}
  course:
    length_m: 25.0
    on_line_fraction: 0.2
    craters: 3
    crater_d_min: 2.0
    crater_d_max: 6.0
    crater_offset_sd: 2.0
    rocks: 3
    rock_offset_sd_m: 2.0
small:
  goal_distance_m: 14.0
  max_steps: 90
  terrain:
    size_m: 32.0
    course: {length_m: 14.0, craters: 2, crater_d_max: 4.0, rocks: 2}
