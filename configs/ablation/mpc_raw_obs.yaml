# Issue-15 check: AC-MPC circle, quick-start settings, no curriculum, squashed Gaussian, raw observations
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
eval_episodes: 64
normalize_obs: false
