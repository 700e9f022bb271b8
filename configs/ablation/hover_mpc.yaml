# Issue-15 check: AC-MPC hover with the new defaults (squashed Gaussian, LR by samples), laptop settings,
# 36 iterations x 25,000 = 0.9 M samples.
track: hover
agent: acmpc
squash: tanh  # the squashed Gaussian this config's results were trained with (AC-MPC's default: tanh_clip)
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 36
eval_episodes: 64
normalize_obs: false
