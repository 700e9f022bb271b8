# The SplitS estimate recipe (configs/splits_transfer_estimate.yaml) plus the gate-clearance penalty: every
# gate pass closer than 0.5 m to the opening's edge (true position) costs 20 per m, so that a policy flown on PX4's
# estimate keeps its distance from the frames (docs/results.md, PX4 SITL).
track: splits
agent: acmpc
squash: tanh  # the squashed Gaussian of the shipped SplitS recipe (AC-MPC's default: tanh_clip)
horizon: 2
mpc_model: rotor
cost: diag
aero_model: realistic
randomize: transfer_estimate
clearance_penalty: 20.0
clearance_margin: 0.5
gate_start_prob: 0.5
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
iterations: 400
seed: 0
threads: 1
eval_episodes: 64
select_every: 8
