# Transfer recipe v1: the quick-start circle config (configs/circle_quick.yaml) trained on the realistic
# world with per-drone plant randomization `transfer_span` (assets/randomization/transfer_span.yaml: mass and
# thrust map +-10 %, motor time constant 25-45 ms, command latency 0-40 ms, drag x0-1.3, rotor inflow x0-1.2), so
# the nominal world, the realistic one and plants around them are all in the training distribution (check:
# quadrace eval RUN --matrix --profile transfer_span). v0 (profile `transfer`, realistic only) flew 0 % on nominal.
# No smoothness term.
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
