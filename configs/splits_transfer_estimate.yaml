# The SplitS transfer recipe (configs/splits_transfer.yaml) on the transfer_estimate profile: the plants of
# transfer_span seen through an estimator's correlated position error (0-0.15 m, 0.3 s), so a policy flown on
# PX4's own estimate keeps its distance from the gate frames (configs/circle_transfer_estimate.yaml on SplitS).
# Selection every 8 iterations keeps the best policy; the final eval flies it.
track: splits
agent: acmpc
squash: tanh  # the squashed Gaussian of the shipped SplitS recipe (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_estimate
gate_start_prob: 0.5
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 400
seed: 0
threads: 1
eval_episodes: 64
select_every: 8
