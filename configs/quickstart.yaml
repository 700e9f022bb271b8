# `make train`: a short AC-MPC training on the circle track that fits a 2-core laptop, without the gate-start
# curriculum: 100 iterations x 25,000 samples = 2.5 M, then a 64-episode eval of RUN/best.
# Differences from the paper's defaults (acmpc/config.py), and why:
#  - hidden [256, 256] instead of [512, 512]: 4x cheaper PPO updates on a CPU;
#  - minibatch 2500 instead of 25,000: with 100 drones x 250 steps = 25,000 samples per iteration the paper's
#    minibatch gives one gradient step per epoch; ten per epoch learn ~10x faster per sample here;
#  - threads 1: one torch thread per process (small MLPs do not scale over threads, and two threads on a busy
#    2-core machine ran many times slower);
#  - select_every 10: every 10 iterations the policy mean is flown from 64 fixed starts and the best so far is
#    kept as RUN/best; the final eval flies RUN/best, so a late PPO collapse cannot become the run's result.
# The action distribution is AC-MPC's default (tanh_clip; docs/training.md, "The action distribution").
# configs/circle_quick.yaml is the same run with the tanh distribution, 4 M samples: the studies' base.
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
iterations: 100
seed: 0
threads: 1
eval_episodes: 64
select_every: 10
