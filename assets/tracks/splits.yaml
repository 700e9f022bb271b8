# The UZH Split-S arena track (Song et al. 2023; Romero et al. 2024). Gate centres and pass directions (yaw of
# the gate's +x axis). Gates 4 and 5 (1-based; indices 3 and 4 here) stand one above the other: the split-S.
# Published lap times for comparison: RL 5.14 s, MPCC 5.03 s (76% success).
name: splits
task: racing
laps: 1
time_limit: 15.0
gates:
  - {pos: [-0.9, -1.27, 3.48], yaw_deg: 0}
  - {pos: [9.09, 6.26, 1.08], yaw_deg: 0}
  - {pos: [9.27, -3.46, 1.17], yaw_deg: -144}
  - {pos: [-4.5, -6.14, 3.4], yaw_deg: 180}
  - {pos: [-4.48, -5.94, 1.05], yaw_deg: 0}
  - {pos: [4.45, -0.8, 1.09], yaw_deg: 88}
  - {pos: [-2.65, 6.51, 1.3], yaw_deg: -163}
start: {pos: [-5.0, 4.5, 1.2], yaw_deg: -45}
world_box: {min: [-10, -8, 0], max: [14, 9, 6]}
