# Transfer recipe v1 for AC-MLP (the paper's comparison needs both agents trained the same way): the
# AC-MLP circle config (configs/ablation/h_f_raw_obs.yaml) with configs/circle_transfer.yaml's world and
# randomization (realistic model + profile transfer_span) and its budget (160 iterations x 25,000 = 4 M samples).
track: circle
agent: acmlp
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
gate_start_prob: 0.0
squash: tanh
init_log_std: 0.0
normalize_obs: false
aero_model: realistic
randomize: transfer_span
seed: 0
threads: 1
eval_episodes: 64
