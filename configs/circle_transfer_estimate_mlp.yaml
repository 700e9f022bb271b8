# The AC-MLP circle transfer recipe (configs/circle_transfer_mlp.yaml) on the transfer_estimate profile: the
# plants of transfer_span seen through an estimator's correlated position error (0-0.15 m, 0.3 s), so a policy
# flown on PX4's own estimate keeps its distance from the gate frames. Selection every 8 iterations keeps the
# best policy; the final eval flies it.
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
randomize: transfer_estimate
seed: 0
threads: 1
eval_episodes: 64
select_every: 8
