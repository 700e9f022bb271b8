# The AC-MPC circle estimate recipe (configs/circle_transfer_estimate.yaml) plus the gate-clearance penalty:
# every gate pass closer than 0.5 m to the opening's edge (true position) costs 20 per m, so that a policy flown
# on PX4's estimate keeps its distance from the frames (docs/results.md, PX4 SITL), with AC-MPC's default
# action distribution (tanh_clip). Selection every 8 iterations keeps the best policy.
track: circle
agent: acmpc
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_estimate
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 160
seed: 1
threads: 1
eval_episodes: 64
smooth_coef: 2.0
select_every: 8
clearance_penalty: 20.0
clearance_margin: 0.5
