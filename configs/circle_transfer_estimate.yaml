# The smooth circle recipe (configs/circle_transfer_smooth.yaml) on the transfer_estimate profile: the plants of
# transfer_span seen through an estimator's correlated position error (0-0.15 m, 0.3 s), so a policy flown on
# PX4's own estimate keeps its distance from the gate frames. Selection every 8 iterations keeps the best policy.
track: circle
agent: acmpc
squash: tanh  # the squashed Gaussian this config's results were trained with (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_estimate
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
seed: 1
threads: 1
eval_episodes: 64
smooth_coef: 2.0
select_every: 8
