# transfer_span (the nominal and the realistic world and plants around them) seen through an estimator's
# correlated position error: per drone a std of 0-0.15 m per axis, correlation time 0.3 s (quadrace.env
# pos_drift). PX4's EKF2 on SITL flights at race speed: 0.04-0.12 m per axis, 0.2-0.5 s (docs/hil.md).
name: transfer_estimate
model: realistic
mass_scale: [0.9, 1.1]
thrust_coeff_scale: [0.9, 1.1]
motor_tau: [0.025, 0.045]
latency: [0.0, 0.04]
drag_scale: [0.0, 1.3]
inflow_scale: [0.0, 1.2]
pos_drift: [0.0, 0.15]
