"""What the ``realistic`` rotor model does, as numbers and a figure (``quadrace aero``, docs/aero.md):

- thrust ratio T / (k Omega^2) at the hover rotor speed vs axial climb speed and vs edgewise speed;
- trimmed level flight at speed V: the forward tilt theta where the body-x drag equals m g sin(theta), the rotor
  speed that then holds altitude, its thrust ratio, and the top level-flight speed (rotor speed at the motor's
  maximum). Equal rotors, no body rates, the drone's own coefficients (``assets/drones/*.yaml``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quadrace.aero import AeroTerms, RotorAero
from quadrace.atomic import save_figure
from quadrace.drone import DroneParams


@dataclass
class Trim:
    speed: float  # m/s
    tilt_deg: float  # forward tilt of the thrust axis
    omega: float  # rad/s per rotor (nan: not reachable)
    thrust_ratio: float  # T / (k Omega^2)
    climb_inflow: float  # m/s along the rotor axis (V sin theta)
    edgewise: float  # m/s in the disc plane (V cos theta)


def _bisect(f, lo: float, hi: float, iters: int = 60) -> float:
    flo = f(lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if (f(mid) > 0) == (flo > 0):
            lo, flo = mid, f(mid)
        else:
            hi = mid
    return 0.5 * (lo + hi)


def rotor_thrust(aero: RotorAero, omega: float, v_c: float, v_e: float) -> float:
    k = aero.k[:1, None]
    if not aero.terms.inflow:
        return float(k[0, 0] * omega**2)
    return float(aero.rotor.thrust(k, np.array([[omega]]), np.array([[v_c]]), np.array([[v_e]]))[0][0, 0])


def thrust_ratio_curves(drone: DroneParams, speeds: np.ndarray) -> dict[str, np.ndarray]:
    """T / (k Omega_h^2) at the hover rotor speed for climb (+), descent (-) and edgewise speeds."""
    aero = RotorAero(drone, 1, AeroTerms.for_model("realistic"))
    wh = np.sqrt(drone.mass * drone.gravity / 4 / drone.thrust_coeff)
    th = drone.thrust_coeff * wh**2
    return {"speed": speeds,
            "climb": np.array([rotor_thrust(aero, wh, v, 0.0) / th for v in speeds]),
            "descent": np.array([rotor_thrust(aero, wh, -v, 0.0) / th for v in speeds]),
            "edgewise": np.array([rotor_thrust(aero, wh, 0.0, v) / th for v in speeds])}


def trim_level_flight(drone: DroneParams, speed: float, model: str = "realistic") -> Trim:
    aero = RotorAero(drone, 1, AeroTerms.for_model(model))
    a, mg = drone.aero, drone.mass * drone.gravity
    dx = (a.drag_linear[0], a.drag_quadratic[0]) if model == "realistic" else (0.0, 0.0)
    dz = (a.drag_linear[2], a.drag_quadratic[2]) if model == "realistic" else (0.0, 0.0)

    def drag(d, v):
        return d[0] * v + d[1] * abs(v) * v

    tilt = 0.0 if speed == 0 else _bisect(lambda t: drag(dx, speed * np.cos(t)) - mg * np.sin(t), 0.0, np.pi / 2)
    v_c, v_e = speed * np.sin(tilt), speed * np.cos(tilt)
    need = (mg * np.cos(tilt) + drag(dz, v_c)) / 4.0  # N per rotor along the rotor axis
    wmax = float(drone.omega_max)
    if rotor_thrust(aero, wmax, v_c, v_e) < need:
        return Trim(speed, np.degrees(tilt), float("nan"), float("nan"), v_c, v_e)
    w = _bisect(lambda om: rotor_thrust(aero, om, v_c, v_e) - need, 0.0, wmax)
    return Trim(speed, np.degrees(tilt), w, need / (drone.thrust_coeff * w**2), v_c, v_e)


def top_level_speed(drone: DroneParams, model: str = "realistic", v_max: float = 80.0) -> float:
    """Largest level-flight speed (m/s) whose trim needs at most the motor's top speed."""
    if not np.isfinite(trim_level_flight(drone, 1.0, model).omega):
        return 0.0
    if np.isfinite(trim_level_flight(drone, v_max, model).omega):
        return v_max
    return _bisect(lambda v: 1.0 if np.isfinite(trim_level_flight(drone, v, model).omega) else -1.0, 1.0, v_max,
                   iters=30)


def plot(drone: DroneParams, path: str) -> dict[str, float]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = np.linspace(0.0, 25.0, 51)
    c = thrust_ratio_curves(drone, speeds)
    trims = [trim_level_flight(drone, float(v)) for v in speeds]
    top = top_level_speed(drone)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(speeds, c["climb"], label="axial climb")
    ax[0].plot(speeds, c["descent"], label="axial descent")
    ax[0].plot(speeds, c["edgewise"], label="edgewise")
    ax[0].axhline(1.0, color="k", lw=0.5)
    ax[0].set(xlabel="hub speed (m/s)", ylabel="T / (k Omega_h^2) at the hover rotor speed",
              title=f"{drone.name}: rotor thrust vs inflow")
    ax[0].legend()
    ratio = [t.thrust_ratio for t in trims]
    ax[1].plot(speeds, ratio, label="thrust ratio T / (k Omega^2)")
    ax[1].plot(speeds, [t.omega / drone.omega_max for t in trims], label="Omega / Omega_max")
    ax[1].plot(speeds, [t.tilt_deg / 90 for t in trims], label="tilt / 90 deg")
    ax[1].axvline(top, color="r", lw=0.8, label=f"top level speed {top:.1f} m/s")
    ax[1].set(xlabel="level-flight speed (m/s)", title="trimmed level flight (realistic)", ylim=(0, 1.6))
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)
    return {"top_level_speed": top}
