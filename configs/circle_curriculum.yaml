# The earlier quick start (100 % success, 3.13 s laps): its defaults pinned, plus the gate-start curriculum.
track: circle
agent: acmpc
horizon: 2
mpc_model: rotor
cost: diag
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
gate_start_prob: 0.5
seed: 0
eval_episodes: 64
squash: tanh_mean
normalize_obs: true
init_log_std: -1.2
lr_anneal_samples: null
