# Issue-15 ablation: AC-MLP on circle, laptop settings, no curriculum, 140 iterations x 25,000 = 3.5 M samples.
# Run with: quadrace train --config THIS --seed S --threads 1 (docs/training.md, "Why the trainer stalled").
track: circle
agent: acmlp
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 140
gate_start_prob: 0.0
eval_episodes: 64
# E: A with the squashed Gaussian (tanh on the sample, not the mean)
squash: tanh
lr_anneal_samples: null  # the previous schedule: anneal over the configured iterations
normalize_obs: true  # the default when this arm ran
init_log_std: -0.5  # the AC-MLP default when this arm ran
