# Gates stacked downward from z = 10 m, passed with normal -z (gate +x axis = world -z): the fast solution
# flips and thrusts downward (the paper's hard case). quat = rotation of +90 deg about world y.
name: vertical
task: racing
laps: 1
time_limit: 10.0
gates:
  - {pos: [0.0, 0.0, 10.0], quat: [0.7071068, 0.0, 0.7071068, 0.0]}
  - {pos: [1.0, 0.0, 7.0], quat: [0.7071068, 0.0, 0.7071068, 0.0]}
  - {pos: [0.0, 0.0, 4.0], quat: [0.7071068, 0.0, 0.7071068, 0.0]}
start: {pos: [0.0, 0.0, 12.0], yaw_deg: 0}
world_box: {min: [-5, -5, 0], max: [5, 5, 14]}
