# Plant randomization spanning the nominal and the realistic world (recipe v1). Per drone, redrawn at
# every reset. On top of `transfer.yaml` (mass and thrust map +-10 %, motor time constant 25-45 ms around the
# identified 33 ms, command latency 0-40 ms: the paper tests 40 ms) the two terms that separate the worlds are
# scaled: drag (linear + quadratic) x0-1.3 and the rotor inflow model's departure from the static thrust map
# x0-1.2. Both at 0 (and latency 0) is the nominal world, both at 1 the realistic one; above 1 leaves room for a
# real drone with more drag or inflow loss than our identified model. Recipe v0 trained on `transfer` (realistic
# only) and flew 0 % on nominal: the nominal world was outside its training distribution.
name: transfer_span
model: realistic
mass_scale: [0.9, 1.1]
thrust_coeff_scale: [0.9, 1.1]
motor_tau: [0.025, 0.045]
latency: [0.0, 0.04]
drag_scale: [0.0, 1.3]
inflow_scale: [0.0, 1.2]
