# The paper's stabilization task: reach and hold (0, 0, 5) m from random starts in a 1 m cube around it.
name: hover
task: hover
target: [0.0, 0.0, 5.0]
start: {pos: [0.0, 0.0, 5.0], yaw_deg: 0}
world_box: {min: [-5, -5, 0.5], max: [5, 5, 9.5]}
time_limit: 5.0
