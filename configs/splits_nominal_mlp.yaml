# The parameter study's AC-MLP policy: configs/splits_transfer_mlp.yaml's agent settings on the nominal
# world, no randomization (400 iterations x 25,000 = 10 M samples; the transfer-trained AC-MLP reached its first
# 90 % training success at 6.0 M).
track: splits
agent: acmlp
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 400
gate_start_prob: 0.5
squash: tanh
init_log_std: 0.0
normalize_obs: false
aero_model: nominal
seed: 0
threads: 1
eval_episodes: 64
