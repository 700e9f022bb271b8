# Transfer recipe v1 on SplitS: configs/circle_transfer.yaml's world and randomization (realistic model +
# profile transfer_span, whose drag / inflow ranges reach the nominal world) on the SplitS track, with the
# gate-start curriculum (half the resets start before a random gate): the one SplitS setting that has learned
# the whole lap here (docs/training.md: 100 % at 2 M samples, nominal world). Budget: 400 iterations x 25,000 = 10 M samples (the shipped splits_acmpc_transfer;
# the paper trained 11 h 30 on a GPU).
# Check: quadrace eval RUN --matrix --profile transfer_span.
track: splits
agent: acmpc
squash: tanh  # the squashed Gaussian this config's results were trained with (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_span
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
