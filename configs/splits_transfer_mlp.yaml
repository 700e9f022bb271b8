# Transfer recipe v1 on SplitS for AC-MLP (the paper's comparison): configs/circle_transfer_mlp.yaml's
# agent settings with configs/splits_transfer.yaml's track, world, randomization, curriculum and budget
# (400 iterations x 25,000 = 10 M samples: the shipped splits_acmlp_transfer).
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
aero_model: realistic
randomize: transfer_span
seed: 0
threads: 1
eval_episodes: 64
