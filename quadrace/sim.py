"""Batched stepping of B drones in one MuJoCo world: inner loop, rotor/aero model, contacts -> crashes.

One control step (50 Hz) = ``substeps`` physics steps (2.5 ms). Each physics step, for all drones at once:
    command (through the latency delay line) -> RateController -> rotor thrust commands -> ESC speed command
    -> motor lag -> RotorAero wrench (+ disturbances) -> MuJoCo xfrc_applied -> mj_step -> contacts,
in one call per substep (``quadrace.substep``: a C++ kernel, or the same step in numpy where it is not built).
No Python loop over drones anywhere in the hot path.

State conventions (docs/conventions.md): p (B,3) world m; q (B,4) wxyz body->world; v (B,3) world m/s;
omega (B,3) body FLU rad/s (= MuJoCo free-joint qvel[3:6]); rotor_speed (B,4) rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import mujoco
import numpy as np

from quadrace import ConfigError
from quadrace.aero import AeroTerms, RotorAero
from quadrace.drone import MAX_LATENCY, DroneParams
from quadrace.rate_controller import RateController
from quadrace.substep import Substeps
from quadrace.track import Track
from quadrace.world import World, build_world

CRASH_NONE, CRASH_GROUND, CRASH_GATE = 0, World.GROUND, World.GATE


@dataclass(frozen=True)
class SimState:
    p: np.ndarray  # (B, 3) m, world
    q: np.ndarray  # (B, 4) wxyz
    v: np.ndarray  # (B, 3) m/s, world
    omega: np.ndarray  # (B, 3) rad/s, body
    rotor_speed: np.ndarray  # (B, 4) rad/s


@dataclass(frozen=True)
class RegionForce:
    """A constant world-frame force (N) on every drone whose position lies inside [box_min, box_max].

    The paper's gust: ``RegionForce(force=(11.5, 0, 0), box_min=(-inf, -inf, 8), box_max=(inf, inf, 10))``.
    """

    force: tuple[float, float, float]
    box_min: tuple[float, float, float] = (-np.inf, -np.inf, -np.inf)
    box_max: tuple[float, float, float] = (np.inf, np.inf, np.inf)


def _plant(bounds: tuple[float, float], realistic_only: bool = False):
    """A ``Randomization`` field: ``bounds``, the widest [low, high] a randomization profile may give it
    (``quadrace.randomization``); ``realistic_only``: simulated on the realistic model only."""
    return field(default=None, metadata={"bounds": bounds, "realistic_only": realistic_only})


@dataclass
class Randomization:
    """Per-drone parameter changes applied to the *plant* only (the inner loop keeps nominal values, as a real
    autopilot would). Each field is a scale factor or value; None = nominal.

    The one list of randomizable plant parameters: a profile's fields and their bounds (``quadrace.randomization``)
    and the env's per-reset draws (``EnvConfig.<field>_range``, drawn in this field order) come from it. A new
    parameter: a field here, its effect in ``Simulator.randomize``, its ``EnvConfig`` range and a test."""

    inertia_scale: float | np.ndarray | None = _plant((0.2, 5.0))  # scalar / (k,) all axes, or (k, 3) per axis
    mass_scale: float | None = _plant((0.2, 5.0))
    thrust_coeff_scale: float | None = _plant((0.2, 5.0))  # the plant's thrust map (the inner loop keeps nominal)
    motor_tau: float | None = _plant((0.001, 0.5))  # s
    latency: float | None = _plant((0.0, 0.2), realistic_only=True)  # s
    drag_scale: float | None = _plant((0.0, 3.0), realistic_only=True)  # linear and quadratic drag x this
    inflow_scale: float | None = _plant((0.0, 2.0), realistic_only=True)  # rotor inflow effects x this (0 = static)
    rate_gain_scale: float | None = _plant((0.2, 5.0))  # the body-rate loop's P gain x this (not PX4's model)


PLANT_PARAMETERS = tuple(f.name for f in fields(Randomization))  # the draw order of EnvConfig's ranges


class Simulator:
    """B drones flying one track in one MuJoCo world."""

    def __init__(
        self,
        drone: DroneParams,
        track: Track,
        num_drones: int = 1,
        model: str = "nominal",
        physics_dt: float = 0.0025,
        control_dt: float = 0.02,
        max_latency: float = MAX_LATENCY,
    ):
        if num_drones < 1:
            raise ConfigError(f"num_drones must be >= 1, got {num_drones}")
        ratio = control_dt / physics_dt
        if abs(ratio - round(ratio)) > 1e-9 or physics_dt > 0.0025 + 1e-12:
            raise ConfigError(f"control_dt {control_dt} must be a multiple of physics_dt {physics_dt} <= 2.5 ms")
        self.drone, self.track, self.model_name = drone, track, model
        self.terms = AeroTerms.for_model(model)
        self.B = num_drones
        self.physics_dt, self.control_dt, self.substeps = physics_dt, control_dt, int(round(ratio))
        self.world = build_world(drone, track, num_drones, physics_dt)
        self.m, self.d = self.world.model, self.world.data
        B = self.B
        self.qpos = self.d.qpos.reshape(B, 7)  # views into MuJoCo's state
        self.qvel = self.d.qvel.reshape(B, 6)
        ids = self.world.body_ids
        assert np.all(np.diff(ids) == 1), "drone bodies must be contiguous"
        self.xfrc = self.d.xfrc_applied[ids[0] : ids[-1] + 1]  # (B, 6) view: world force, world torque
        self._xmat = self.d.xmat[ids[0] : ids[-1] + 1]  # (B, 9) view: body -> world rotations (row-major)
        self.ctrl: RateController = RateController(drone, B)
        self.aero = RotorAero(drone, B, self.terms)
        # the physics step (C++ when built, else numpy): its buffers hold the rotor speeds
        self._sub = Substeps(B, self.substeps, self.qvel, self._xmat, self.xfrc, self.aero._vi)
        self.specific_force = np.zeros((B, 3))  # last body-frame non-gravitational acceleration, m/s^2
        self.disturbances: list[RegionForce] = []
        # Latency delay line (physics-rate ring buffer of commands), per-drone delay in physics steps.
        self._delay_len = int(round(max_latency / physics_dt)) + 1
        self._cmd_buf = np.zeros((self._delay_len, B, 4))
        self._drone_index = np.arange(B)
        self._buf_head = 0
        self.delay_steps = np.zeros(B, dtype=np.int64)
        self._uniform_delay: int | None = 0
        if self.terms.latency:
            self.set_latency(np.full(B, drone.aero.latency))
        self.time = 0.0
        self.warnings: dict[str, int] = {}  # MuJoCo instability warnings seen (see _check_warnings)
        self._nominal_mass = self.m.body_mass[ids].copy()
        self._nominal_inertia = self.m.body_inertia[ids].copy()
        mujoco.mj_forward(self.m, self.d)

    # ------------------------------------------------------------------ state
    @property
    def rotor_speed(self) -> np.ndarray:
        """(B, 4) rad/s rotor speeds (a view: writes go to the state)."""
        return self._sub.W.T

    @rotor_speed.setter
    def rotor_speed(self, value: np.ndarray) -> None:
        np.copyto(self._sub.W, np.asarray(value, dtype=float).T)

    def state(self) -> SimState:
        return SimState(
            p=self.qpos[:, :3].copy(),
            q=self.qpos[:, 3:7].copy(),
            v=self.qvel[:, :3].copy(),
            omega=self.qvel[:, 3:6].copy(),
            rotor_speed=self.rotor_speed.copy(),
        )

    def use_rate_loop(self, loop) -> None:
        """Fly with PX4's rate loop (``quadrace.rate_controller.PX4RateLoop``) instead of ours; None: ours."""
        from quadrace.rate_controller import PX4RateController

        self.ctrl = RateController(self.drone, self.B) if loop is None else \
            PX4RateController(self.drone, self.B, loop, self.physics_dt)

    def snapshot(self) -> dict:
        """Everything that evolves or is randomized, as plain arrays (for exact save/restore of a run)."""
        d, m, a = self.d, self.m, self.aero
        return {
            "qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "qacc_warmstart": d.qacc_warmstart.copy(),
            "time": d.time, "sim_time": self.time, "rotor_speed": self.rotor_speed.copy(),
            "cmd_buf": self._cmd_buf.copy(), "buf_head": self._buf_head, "delay_steps": self.delay_steps.copy(),
            "body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(),
            "aero_k": a.k.copy(), "aero_tau": a.tau.copy(), "aero_drag_lin": a.drag_lin.copy(),
            "aero_drag_quad": a.drag_quad.copy(), "aero_inflow_scale": a.inflow_scale.copy(),
            "v_induced": None if a.v_induced is None else a.v_induced.copy(),
            "rate_loop": self.ctrl.state(),
        }

    def restore(self, st: dict) -> None:
        """Inverse of ``snapshot`` (snapshots written before the drag fields existed restore without them)."""
        d, m, a = self.d, self.m, self.aero
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:] = st["qpos"], st["qvel"], st["qacc_warmstart"]
        d.time = st["time"]
        self.time = st.get("sim_time", self.time)
        self.rotor_speed[:], self._cmd_buf[:] = st["rotor_speed"], st["cmd_buf"]
        self._buf_head, self.delay_steps = st["buf_head"], np.array(st["delay_steps"])
        self._note_delays()
        m.body_mass[:], m.body_inertia[:] = st["body_mass"], st["body_inertia"]
        a.k[:], a.tau[:] = st["aero_k"], st["aero_tau"]
        vi = st.get("v_induced")  # older snapshots: none, the inflow model starts from its hover value
        a.v_induced = None if vi is None else np.array(vi)
        self.ctrl.load(st.get("rate_loop") or {})
        if "aero_drag_lin" in st:
            a.drag_lin[:], a.drag_quad[:] = st["aero_drag_lin"], st["aero_drag_quad"]
        if "aero_inflow_scale" in st:
            a.inflow_scale[:] = st["aero_inflow_scale"]
        mujoco.mj_forward(m, d)

    def set_state(
        self,
        idx: np.ndarray,
        p: np.ndarray,
        q: np.ndarray,
        v: np.ndarray | None = None,
        omega: np.ndarray | None = None,
        rotor_speed: np.ndarray | None = None,
    ) -> None:
        """Place drones ``idx`` (k,) at p (k,3), q (k,4); v, omega default 0, rotors default to hover speed."""
        idx = np.asarray(idx)
        k = idx.shape[0]
        self.qpos[idx, :3] = p
        self.qpos[idx, 3:7] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        self.qvel[idx, :3] = 0.0 if v is None else v
        self.qvel[idx, 3:6] = 0.0 if omega is None else omega
        if rotor_speed is None:
            hover = np.sqrt(self.drone.mass * self.drone.gravity / 4.0 / self.aero.k[idx])
            rotor_speed = np.repeat(hover[:, None], 4, axis=1)
        self.rotor_speed[idx] = rotor_speed
        self.ctrl.reset(idx)
        if self.aero.v_induced is not None:  # the inflow warm start of a placed drone: its hover value
            vh = self.aero.rotor.constants(self.aero.k[idx])[2]
            self.aero.v_induced[idx] = vh[:, None] * self.rotor_speed[idx]
        hover_cmd = np.zeros((k, 4))
        hover_cmd[:, 0] = self.drone.gravity
        self._cmd_buf[:, idx] = hover_cmd
        mujoco.mj_kinematics(self.m, self.d)

    # ------------------------------------------------------------------ randomization / disturbance hooks
    def set_latency(self, latency: np.ndarray) -> None:
        """Per-drone command latency (B,) s, rounded to physics steps."""
        steps = np.round(np.asarray(latency, dtype=float) / self.physics_dt).astype(np.int64)
        if np.any(steps < 0) or np.any(steps >= self._delay_len):
            raise ConfigError(f"latency must be in [0, {(self._delay_len - 1) * self.physics_dt:.3f}] s")
        self.delay_steps = np.broadcast_to(steps, (self.B,)).copy()
        self._note_delays()

    def _note_delays(self) -> None:
        """Cache whether every drone has the same delay (then the delay line reads one row, no gather)."""
        d = self.delay_steps
        self._uniform_delay = int(d[0]) if np.all(d == d[0]) else None

    def randomize(self, idx: np.ndarray, r: Randomization) -> None:
        """Apply plant parameter changes to drones ``idx`` (k,) (the inner loop keeps the nominal drone).

        Each field of ``r`` is a scalar for all k drones or a (k,) array, one value per drone."""
        idx = np.asarray(idx)
        body = self.world.body_ids[idx]
        d = self.drone

        def col(v: float | np.ndarray) -> np.ndarray:  # (k, 1) so it scales (k, 3) rows
            return np.broadcast_to(np.asarray(v, dtype=float), idx.shape)[:, None]

        if r.mass_scale is not None:
            self.m.body_mass[body] = self._nominal_mass[idx] * col(r.mass_scale)[:, 0]
        if r.inertia_scale is not None:  # scalar / (k,): all axes; (k, 3): per body axis
            s = np.asarray(r.inertia_scale, dtype=float)
            self.m.body_inertia[body] = self._nominal_inertia[idx] * (s if s.ndim == 2 else col(s))
        if r.thrust_coeff_scale is not None:
            self.aero.k[idx] = d.thrust_coeff * col(r.thrust_coeff_scale)[:, 0]
        if r.drag_scale is not None:
            self.aero.drag_lin[idx] = d.aero.drag_linear * col(r.drag_scale)
            self.aero.drag_quad[idx] = d.aero.drag_quadratic * col(r.drag_scale)
        if r.inflow_scale is not None:
            self.aero.inflow_scale[idx] = col(r.inflow_scale)[:, 0]
        if r.rate_gain_scale is not None:
            if not hasattr(self.ctrl, "gain"):
                raise ConfigError("rate_gain_scale randomizes quadrace's rate loop; the PX4 rate-loop model has its "
                                  "own gains (quadrace.rate_controller.PX4RateLoop)")
            self.ctrl.gain[idx] = d.rate_gain * col(r.rate_gain_scale)
        if r.motor_tau is not None:
            self.aero.tau[idx] = r.motor_tau
        if r.latency is not None:
            lat = self.delay_steps * self.physics_dt
            lat[idx] = r.latency
            self.set_latency(lat)

    def _disturbance_force(self, p: np.ndarray) -> np.ndarray | None:
        if not self.disturbances:
            return None
        f = np.zeros_like(p)
        for region in self.disturbances:  # a loop over regions (few), batched over drones
            inside = np.all((p >= region.box_min) & (p <= region.box_max), axis=1)
            f[inside] += region.force
        return f

    # ------------------------------------------------------------------ stepping
    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One control step with action (B, 4) = [c m/s^2, wx, wy, wz rad/s] (already clipped by the caller).

        Returns crash kind (B,) int (0 none, 1 ground, 2 gate) of any contact during the step.
        """
        crash = np.zeros(self.B, dtype=np.int64)
        sub, ctrl = self._sub, self.ctrl
        fuse = type(ctrl) is RateController  # our P loop runs inside the fused step; PX4's as it is
        sub.prepare(self, fuse)
        cmds = self._commands(np.asarray(action, dtype=float), sub.CMD)  # (S, 4, B)
        native = sub.native and sub.native_now
        if fuse and not native:
            sub.mass_c(cmds)
        for s in range(self.substeps):
            if s == 0:  # (later substeps find mj_step1 run at the end of the one before: _physics_step)
                mujoco.mj_step1(self.m, self.d)
            if not fuse:
                sub.speed_command(ctrl.rotor_thrusts(cmds[s, 0], cmds[s, 1:].T, self.qvel[:, 3:6]))
            if native:
                sub.native_step(s, self.aero)
            else:
                sub.read_state(self.qvel, self._xmat)
                if fuse:
                    sub.rate_loop(s, cmds[s])
                sub.wrench(self.aero)
                np.copyto(self.xfrc, sub.FW.reshape(6, self.B).T)
            self._physics_step(crash, last=s == self.substeps - 1)
        self._note_specific_force()
        self._check_warnings()
        return crash

    def _check_warnings(self) -> None:
        """MuJoCo resets the *whole* world when accelerations blow up (BADQACC) or contacts overflow; that
        would silently teleport every drone, so count it where callers can see it (``warnings``)."""
        for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                  mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_CONTACTFULL):
            n = int(self.d.warning[w].number)
            if n:
                self.warnings[w.name] = self.warnings.get(w.name, 0) + n
                self.d.warning[w].number = 0

    def step_rotor_commands(self, omega_cmd: np.ndarray, substeps: int = 1) -> np.ndarray:
        """Drive the rotors directly with ESC speed commands (B, 4) rad/s for ``substeps`` physics steps
        (the PX4 lockstep path: PX4 runs the rate loop). Returns crash kinds (B,)."""
        crash = np.zeros(self.B, dtype=np.int64)
        sub = self._sub
        sub.prepare(self, False)
        native = sub.native and sub.native_now
        wc = np.clip(omega_cmd, 0.0, self.aero.omega_max[:, None]).T
        for s in range(substeps):
            if s == 0:
                mujoco.mj_step1(self.m, self.d)
            np.copyto(sub.WC, wc)
            if native:
                sub.native_step(0, self.aero)
            else:
                sub.read_state(self.qvel, self._xmat)
                sub.wrench(self.aero)
                np.copyto(self.xfrc, sub.FW.reshape(6, self.B).T)
            self._physics_step(crash, last=s == substeps - 1)
        self._note_specific_force()
        return crash

    def _commands(self, action: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``out`` (S, 4, B) := the command each substep of this control step sees through the delay line (one
        gather for all substeps, the ring buffer then written S rows ahead, as S single-row steps would)."""
        S, L = self.substeps, self._delay_len
        if not self.terms.latency or self._uniform_delay == 0:
            np.copyto(out, action.T)
            return out
        s = np.arange(S)
        heads = self._buf_head + 1 + s  # the row substep s writes
        if self._uniform_delay is not None:  # the same latency for all (no randomization)
            d = self._uniform_delay
            seen = self._cmd_buf[(heads - d) % L]  # (S, B, 4); rows from this step (s >= d) are set below
            seen[d:] = action
        else:
            seen = self._cmd_buf[(heads[:, None] - self.delay_steps) % L, self._drone_index]
            np.copyto(seen, action, where=(s[:, None] >= self.delay_steps)[:, :, None])
        self._cmd_buf[heads % L] = action
        self._buf_head = int(heads[-1] % L)
        np.copyto(out, seen.transpose(0, 2, 1))
        return out

    def _physics_step(self, crash: np.ndarray, last: bool) -> None:
        """MuJoCo's step with the wrench in ``xfrc_applied`` (+ disturbances), then its contacts.

        ``mj_step1`` then ``mj_step2`` is ``mj_step`` (Euler); between them MuJoCo's ``xmat`` holds every drone's
        rotation of the current qpos, which the substep reads instead of computing it. The next substep's
        ``mj_step1`` runs here (``last``: not after the control step's last one: the state may be set before the
        next step, which runs its own)."""
        if self.disturbances:
            self.xfrc[:, :3] += self._disturbance_force(self.qpos[:, :3])
        mujoco.mj_step2(self.m, self.d)
        self.time += self.physics_dt
        if self.d.ncon:  # the contacts of the state just stepped from (mj_step1's)
            self._record_contacts(crash)
        if not last:
            mujoco.mj_step1(self.m, self.d)

    def _note_specific_force(self) -> None:
        """``specific_force`` (B, 3) m/s^2: the last physics step's body force over the plant's mass."""
        self.specific_force = self._sub.FT[0].T / self.m.body_mass[self.world.body_ids][:, None]

    def _record_contacts(self, crash: np.ndarray) -> None:
        geoms = self.d.contact.geom[: self.d.ncon]  # (ncon, 2)
        drone = self.world.geom_drone[geoms]  # (ncon, 2), -1 for static geoms
        kind = self.world.geom_kind[geoms]
        which = drone.max(axis=1)
        other_kind = np.where(drone[:, 0] >= 0, kind[:, 1], kind[:, 0])
        ok = which >= 0
        # gate (2) wins over ground (1) when both happen in one step
        np.maximum.at(crash, which[ok], other_kind[ok])
