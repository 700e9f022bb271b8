"""Our drone in PX4's units: collective thrust -> PX4's normalized thrust, PX4's torque units, and the parameter
set that makes PX4 fly our airframe with the training inner loop (``quadrace.rate_controller``).

Thrust model: PX4 passes the normalized thrust t in [0, 1] through the rate controller and the
allocator; with THR_MDL_FAC matched to the motors the total thrust is t * N * T_max, so
    t = c * m / (N * T_max),  hover t = m g / (N T_max)     (c = mass-normalized collective thrust, m/s^2).
On our PX4 SITL bridge the motors are linear in thrust (THR_MDL_FAC = 0). On a real vehicle identify THR_MDL_FAC
(thrust stand or PX4's thrust-curve guide) or the hover thrust will be off.
"""

from __future__ import annotations

import numpy as np

from hil import frames
from quadrace.drone import DroneParams
from quadrace.rate_controller import px4_torque_units  # noqa: F401  (re-exported: PX4 units live with the loop)


def normalized_thrust(c: float | np.ndarray, drone: DroneParams) -> np.ndarray:
    """Collective c (m/s^2) -> PX4 normalized thrust in [0, 1] (linear thrust path, see module doc)."""
    return np.clip(np.asarray(c) * drone.mass / drone.collective_thrust_max, 0.0, 1.0)


def hover_thrust(drone: DroneParams) -> float:
    return float(drone.mass * drone.gravity / drone.collective_thrust_max)


PX4_STOPPING_LIMITS = {"MPC_JERK_AUTO": 80.0, "MPC_ACC_HOR": 15.0, "MPC_JERK_MAX": 80.0, "MPC_ACC_HOR_MAX": 15.0}


def px4_params_for(drone: DroneParams, sitl: bool, real: bool = False) -> dict[str, float | int]:
    """PX4 parameters for flying ``drone`` in body-rate offboard (names/values explained in docs/hil.md).

    On a real vehicle only what the flight needs: Land on offboard loss, after 0.5 s, and auto-mode jerk and
    acceleration limits that let PX4's Land stop the vehicle from racing speed (its RC, data-link and
    hover-thrust settings stay the owner's; every value is put back after the flight). In simulation (SIH, our
    SITL world) also no RC required and no data-link action, and offboard loss after 0.1 s (lockstep has no link
    jitter; the last rate setpoint flown for 0.5 s at racing rates flips the vehicle before PX4 takes over); for
    our SITL world the airframe
    geometry, thrust, roll/pitch airmode (torque at zero collective, as the world's allocation gives it) and
    the rate loop set to the training inner loop (``quadrace.rate_controller``: torque = J rate_gain
    (omega_cmd - omega), no integrator, no filtering): P = J rate_gain / px4_torque_units, I = D = FF = 0 and
    PX4's 2 Hz yaw-torque low-pass off.
    """
    params: dict[str, float | int] = {
        # offboard loss -> Land (PX4's default with no RC falls back to Return = climb); Land still works when
        # quadrace itself is gone, and the safety pilot's RC can take over
        "COM_OBL_RC_ACT": 4,
        "COM_OF_LOSS_T": 0.5,
        # PX4's auto modes (Land, Hold) start their jerk-limited trajectory from the vehicle's acceleration: from a
        # racing turn PX4's default jerk and acceleration limits take seconds to cancel it and the vehicle flies
        # far out of the track (docs/results.md, PX4 SITL)
        **PX4_STOPPING_LIMITS,
    }
    if real:
        return params
    params |= {
        "MPC_THR_HOVER": round(hover_thrust(drone), 4),  # land detector + hover-thrust estimator init
        "COM_RC_IN_MODE": 4,  # no RC in simulation (never on a real vehicle: the safety pilot's RC stays on)
        "NAV_DLL_ACT": 0,
        "COM_OF_LOSS_T": 0.1,
        # offboard loss -> Hold: PX4 stops at height, then the flight loop lands it (Flight._land_once_held).
        # Land stops while it descends, and from racing speed it touched down moving (docs/results.md, PX4 SITL)
        "COM_OBL_RC_ACT": 5,
    }
    if not sitl:
        return params
    P = drone.inertia * drone.rate_gain / px4_torque_units(drone)
    params |= {"THR_MDL_FAC": 0.0, "CA_ROTOR_COUNT": 4, "MC_YAW_TQ_CUTOFF": 0.0, "MC_AIRMODE": 1}
    for ax, name in enumerate(("ROLL", "PITCH", "YAW")):
        params |= {f"MC_{name}RATE_P": round(float(P[ax]), 5), f"MC_{name}RATE_I": 0.0,
                   f"MC_{name}RATE_D": 0.0, f"MC_{name}RATE_FF": 0.0, f"MC_{name}RATE_K": 1.0}
    pos, km = frames.rotor_geometry_frd(drone.rotor_positions, drone.rotor_spin, drone.yaw_torque_coeff)
    for i in range(len(km)):
        params[f"CA_ROTOR{i}_PX"] = round(float(pos[i, 0]), 4)
        params[f"CA_ROTOR{i}_PY"] = round(float(pos[i, 1]), 4)
        params[f"CA_ROTOR{i}_CT"] = round(float(drone.thrust_max), 4)
        params[f"CA_ROTOR{i}_KM"] = round(float(km[i]), 4)
    return params


# What PX4's EKF2 fuses in SITL (``fly --sitl-ekf2``): "gps" = PX4's defaults (the bridge's simulated GPS, baro
# and magnetometer: an outdoor vehicle); "mocap" = the mocap-lab setup of ``fly --hil real --mocap`` (docs/hil.md):
# the bridge's emulated mocap (ODOMETRY, estimator_type VISION, 50 Hz) for position, velocity and yaw, GPS, baro
# and magnetometer off. Set at boot (PX4 SITL's PX4_PARAM_<name> environment): EKF2 picks its aiding sources when
# it starts. EKF2_EV_DELAY = the emulated mocap's latency (hil.px4_bridge.BridgeConfig.mocap_latency, 10 ms), as a
# lab sets it from its logs; noise from the message's covariance.
SITL_EKF2_AIDING: dict[str, dict[str, float | int]] = {
    "gps": {},
    "mocap": {"EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "EKF2_GPS_CTRL": 0, "EKF2_BARO_CTRL": 0, "EKF2_MAG_TYPE": 5,
              "EKF2_EV_DELAY": 10.0, "EKF2_EV_NOISE_MD": 0},
}
