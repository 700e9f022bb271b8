# Issue-15 check: AC-MPC circle, quick-start settings, no curriculum, squashed Gaussian, initial log-std -2.3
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
gate_start_prob: 0.0
squash: tanh
init_log_std: -2.3
eval_episodes: 64
normalize_obs: true  # the default when this arm ran
