# Transfer recipe v1 + the temporal smoothness loss: configs/circle_transfer.yaml with smooth_coef 2
# (CAPS' temporal term on the policy's mean action, acmpc/action_smoothness.py). The shipped
# circle_acmpc_smooth is this config, seed 1 (`quadrace train --config configs/circle_transfer_smooth.yaml
# --seed 1`; 4 M samples, 76 min with two other trainings on the two cores). Not the reward's action-rate
# penalty: that one trained away exploration instead (docs/training.md).
track: circle
agent: acmpc
squash: tanh  # the squashed Gaussian this config's results were trained with (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_span
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
seed: 0
threads: 1
eval_episodes: 64
smooth_coef: 2.0
# keep the best policy on the training world as RUN/best (every 8 iterations; training itself is unchanged)
select_every: 8
