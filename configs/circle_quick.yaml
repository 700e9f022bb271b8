# The README's main job: a short AC-MPC training on the circle track that fits a 2-core laptop (<= 15 min:
# 160 iterations x 25,000 samples at ~6,000 samples/s = ~11 min, then a 64-episode eval).
# Differences from the paper's defaults (acmpc/config.py), and why:
#  - hidden [256, 256] instead of [512, 512]: 4x cheaper PPO updates on a CPU;
#  - gate_start_prob 0.5: without it this run (seed 0, 2 threads) hovered after 3-5 gates (0 % success after
#    2.75 M and 4 M samples); with it the same run learns the lap (see docs/training.md);
#  - minibatch 2500 instead of 25,000: with 100 drones x 250 steps = 25,000 samples per iteration the paper's
#    minibatch gives one gradient step per epoch; ten per epoch learn ~10x faster per sample here.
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
gate_start_prob: 0.5   # curriculum: half the resets start before a random gate (see docs/training.md)
seed: 0
eval_episodes: 64
