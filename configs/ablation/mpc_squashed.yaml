# Issue-15 check: AC-MPC on circle, the quick-start settings without the curriculum, squashed Gaussian.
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
normalize_obs: true  # the default when this arm ran
