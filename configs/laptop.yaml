# Laptop settings for any track: `quadrace train --config configs/laptop.yaml --track splits --iterations 400`.
# Same changes from the paper's defaults as configs/circle_quick.yaml (see there).
drones: 100
n_steps: 250
minibatch_size: 2500
epochs: 10
hidden: [256, 256]
