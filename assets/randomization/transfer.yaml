# Plant randomization for sim-to-real transfer (per drone, redrawn at every reset). Ranges follow the paper's list
# ("thrust map, mass, latency, drag and initial state"): +-10 % mass and thrust map (a battery's sag and prop
# wear move the thrust map by about that much), motor time constant 25-45 ms around the identified 33 ms,
# command latency 0-40 ms (the paper tests 40 ms). Drag is not randomized yet. Used by `quadrace eval --matrix`.
name: transfer
model: realistic
mass_scale: [0.9, 1.1]
thrust_coeff_scale: [0.9, 1.1]
motor_tau: [0.025, 0.045]
latency: [0.0, 0.04]
