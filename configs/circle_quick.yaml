# The base of the circle studies (docs/results.md, "Training studies"): AC-MPC on the circle track on a 2-core
# laptop, without the gate-start curriculum (160 iterations x 25,000 samples = 4 M; then a 64-episode eval).
# `make train` runs configs/quickstart.yaml (this run with AC-MPC's default distribution, RUN/best, 2.5 M).
# It is configs/ablation/mpc_raw_obs.yaml (docs/training.md, "Why the trainer stalled") with seed 0.
# Differences from the paper's defaults (acmpc/config.py), and why:
#  - hidden [256, 256] instead of [512, 512]: 4x cheaper PPO updates on a CPU;
#  - minibatch 2500 instead of 25,000: with 100 drones x 250 steps = 25,000 samples per iteration the paper's
#    minibatch gives one gradient step per epoch; ten per epoch learn ~10x faster per sample here;
#  - threads 1: one torch thread per process (small MLPs do not scale over threads, and two threads on a busy
#    2-core machine ran many times slower); the measured runs used one thread.
# The previous quick start (normalized observations + gate_start_prob 0.5) is configs/circle_curriculum.yaml.
track: circle
agent: acmpc
squash: tanh  # the squashed Gaussian the studies ran with (AC-MPC's default: tanh_clip, docs/training.md)
horizon: 2
mpc_model: rotor
cost: diag
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
seed: 0
threads: 1
eval_episodes: 64
