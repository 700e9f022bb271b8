# The AC-MLP circle estimate recipe (configs/circle_transfer_estimate_mlp.yaml) plus the gate-clearance penalty:
# every gate pass closer than 0.5 m to the opening's edge (true position) costs 20 per m, so that a policy flown
# on PX4's estimate keeps its distance from the frames (docs/results.md, PX4 SITL). Selection every 8
# iterations keeps the best policy; the final eval flies it.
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
clearance_penalty: 20.0
clearance_margin: 0.5
seed: 0
threads: 1
eval_episodes: 64
select_every: 8
