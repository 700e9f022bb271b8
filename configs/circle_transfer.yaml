# Transfer recipe, first version (issue 8): the quick-start circle config (configs/circle_quick.yaml) trained on
# the realistic world with per-drone plant randomization (assets/randomization/transfer.yaml: mass and thrust
# map +-10 %, motor time constant 25-45 ms, command latency 0-40 ms), so the policy meets the plants it will be
# evaluated on (quadrace eval RUN --matrix). No smoothness term yet.
track: circle
agent: acmpc
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
seed: 0
threads: 1
eval_episodes: 64
