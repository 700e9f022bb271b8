# Gates at one height with lateral offsets: the vehicle must turn left and right.
name: horizontal
task: racing
laps: 1
time_limit: 12.0
gates:
  - {pos: [4.0, 0.0, 2.0], yaw_deg: 0}
  - {pos: [9.0, 2.5, 2.0], yaw_deg: 20}
  - {pos: [14.0, -2.5, 2.0], yaw_deg: -20}
  - {pos: [19.0, 2.5, 2.0], yaw_deg: 20}
  - {pos: [24.0, 0.0, 2.0], yaw_deg: 0}
start: {pos: [0.0, 0.0, 2.0], yaw_deg: 0}
world_box: {min: [-3, -8, 0], max: [28, 8, 6]}
