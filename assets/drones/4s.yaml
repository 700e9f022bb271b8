# The "4s" racing quadrotor of Song et al. 2023 ("Reaching the limit in autonomous racing: optimal control
# versus reinforcement learning", Science Robotics) and of the AC-MPC paper (Romero et al. 2024).
# Units: SI. Frames: body FLU (x forward, y left, z up), see docs/conventions.md.
# Rotor order = PX4 quad-X order: 0 front-right, 1 rear-left, 2 front-left, 3 rear-right.
name: 4s
mass: 0.752                       # kg                      [Song 2023, Table S1]
inertia: [0.0025, 0.0021, 0.0043]  # kg m^2, diag, body axes [Song 2023, Table S1]
rotor_positions:                  # m, body FLU             [Song 2023: arm (+-0.075, +-0.10)]
  - [ 0.075, -0.10, 0.0]          # 0 front-right
  - [-0.075,  0.10, 0.0]          # 1 rear-left
  - [ 0.075,  0.10, 0.0]          # 2 front-left
  - [-0.075, -0.10, 0.0]          # 3 rear-right
# Sign of the yaw reaction torque per newton of thrust (z-up). PX4 quad-X: rotors 0,1 spin CCW seen from
# above -> reaction torque -z; rotors 2,3 spin CW -> +z.
rotor_spin: [-1, -1, 1, 1]
thrust_coeff: 1.562522e-6         # N / (rad/s)^2, T = k * Omega^2   [Song 2023]
thrust_min: 0.0                   # N per rotor
thrust_max: 8.5                   # N per rotor (34 N total, thrust-to-weight 4.61)  [Song 2023]
yaw_torque_coeff: 0.022           # N m per N of thrust      [Song 2023: kappa = 0.022]
motor_tau: 0.033                  # s, first-order lag on rotor speed  [Song 2023]
rate_limits: [10.0, 10.0, 4.0]    # rad/s, body-rate command limits    [AC-MPC paper / public code]
gravity: 9.81                     # m/s^2
rate_gain: [20.0, 20.0, 10.0]     # 1/s, body-rate P gain of the inner loop (tuned here, see docs/aero.md)
collision_half_size: [0.12, 0.14, 0.03]  # m, box around arms + props for contacts
aero:
  # Linear drag, body axes: F = -D v_b. x, y: rotor drag (H-force, linear in airspeed at a given rotor speed,
  # Faessler 2018) and body drag, identified together  [agile_flight blackbird.yaml "BEM drag model, used for
  # MPC": 0.26, 0.28, 0.42]. z: the identified 0.42 N/(m/s) lumps the rotors' axial inflow (thrust falls with
  # climb speed), which the rotor model below computes per rotor from each hub's velocity: 4 x 0.0674 = 0.270
  # N/(m/s) at hover. The body keeps the rest, 0.42 - 0.27 = 0.15, so the total at hover is the identified value
  # and nothing is counted twice (tests/test_world_physics.py checks the sum).
  drag_linear: [0.26, 0.28, 0.15]         # N / (m/s)
  # Small quadratic (parasitic) drag: F = -Dq |v_b| v_b   [estimate, ~1/2 rho Cd A with Cd A ~ 0.01 m^2]
  drag_quadratic: [0.005, 0.005, 0.01]    # N / (m/s)^2
  # Rotor inflow (quadrace/aero.py RotorInflow, docs/aero.md): blade element + Glauert momentum theory with the
  # hub's climb and edgewise velocity; no thrust in an axial climb at the advance ratio J = 2 pi V / (Omega D)
  # = J0   [McCormick, Aerodynamics of V/STOL Flight; 5x4.x racing props: J0 ~ 0.8 (pitch/diameter ~ 0.9 less
  # the blade's zero-lift offset); rotor radius as agilib's BEM (0.065 m) within 2 %]
  prop_diameter: 0.127                    # m (5 inch)
  zero_thrust_advance_ratio: 0.8          # J0, typical of 5x4.x racing props
  # Optional separate H-force F_h = -c_h (sum Omega_i) [v_bx, v_by, 0] (quadrace.aero.AeroTerms.h_force); off
  # in `realistic`: the identified linear x/y drag above already contains the rotor drag
  h_force_coeff: 2.0e-5                   # N / (m/s) / (rad/s)  (~0.09 N/(m/s) at hover)
  air_density: 1.204                      # kg/m^3 (20 C, sea level; agilib's BEM default)
  # Command latency of `realistic` (state measured -> rotors commanded), an estimate of an offboard mocap stack:
  # mocap ~5-10 ms + companion -> PX4 MAVLink ~2.5 ms (median SET_ATTITUDE_TARGET echo measured on PX4 SITL
  # loopback) + PX4 rate loop / ESC update ~5 ms, rounded up. Not measured on a vehicle.
  # The eval matrix also tests 40 ms (the paper's test; Song et al. 2023 simulate a 40 ms system delay).
  latency: 0.02                           # s
