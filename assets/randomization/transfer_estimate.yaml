# transfer_span (the nominal and the realistic world and plants around them) seen through an estimator's
# correlated position error: per drone a std of 0-0.15 m per axis, correlation time 0.3 s (quadrace.env
# pos_drift), the size of PX4's EKF2 error at race speed (docs/results.md, PX4 SITL).
name: transfer_estimate
model: realistic
mass_scale: [0.9, 1.1]
thrust_coeff_scale: [0.9, 1.1]
motor_tau: [0.025, 0.045]
latency: [0.0, 0.04]
drag_scale: [0.0, 1.3]
inflow_scale: [0.0, 1.2]
pos_drift: [0.0, 0.15]
