# The parameter study's AC-MPC policy (the paper's setting): SplitS trained on the nominal world, no
# randomization, with the gate-start curriculum (the one SplitS setting that learned the whole lap here).
# configs/splits_transfer.yaml minus the realistic world and the randomization; 320 iterations x 25,000 = 8 M
# samples (an earlier nominal SplitS AC-MPC run of these settings: 100 % at 6.1 M, lap 5.81 s at 8.6 M).
track: splits
agent: acmpc
squash: tanh  # the squashed Gaussian this config's results were trained with (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: nominal
gate_start_prob: 0.5
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 320
seed: 0
threads: 1
eval_episodes: 64
