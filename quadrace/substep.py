"""The physics substep of all B drones at once (``Simulator``'s hot path): one C++ call, or few numpy calls.

Per substep: rate loop -> ESC speed command -> motor lag -> rotor / aero wrench -> world frame -> MuJoCo's
``xfrc_applied``. The arithmetic is that of ``RateController.rotor_thrusts``, ``RotorAero.speed_for_thrust`` /
``motor_step`` / ``wrench`` (the same products and sums; the allocation, the torque arms and the world-frame rotation
sum in another order, equal to ~1e-16); the rotation is MuJoCo's own ``xmat`` of the current state (read between
``mj_step1`` and ``mj_step2``), not computed again.

Two implementations of the same step: the C++ kernel ``quadrace._substep`` (``csrc/substep.cpp``, built by
setup.py: one loop over drones, no per-call overhead), used where it is built and current; else numpy, with every
array component-major, (component, B) or (rotor, B), so that each call runs over contiguous rows (a (B, 3) column
slice or a (B, 1) broadcast costs numpy several times a contiguous row) into a buffer made once. Per-drone
parameters are laid out once per control step (``prepare``), not per substep. docs/performance.md has the speeds.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np

SRC = Path(__file__).resolve().parent / "csrc" / "substep.cpp"  # present in a checkout, not in a wheel
ABI_VERSION = 1
NATIVE_ROWS = 25  # the C++ kernel's per-drone parameter rows (P) and constants (C), in its enum order
NATIVE_CONSTS = 40
FUSE_LOOP, INFLOW, DRAG_LIN, DRAG_QUAD, H_FORCE, BLEND, WARM = 1, 2, 4, 8, 16, 32, 64


def _load_core():
    """The C++ substep (``quadrace._substep``, built by setup.py), or None: the numpy step runs instead."""
    try:
        from quadrace import _substep
    except ImportError:
        return None
    stale = SRC.exists() and hashlib.sha256(SRC.read_bytes()).hexdigest() != _substep.SOURCE_SHA
    if (_substep.ABI_VERSION, _substep.NROWS, _substep.NCONSTS) != (ABI_VERSION, NATIVE_ROWS, NATIVE_CONSTS) or stale:
        warnings.warn(f"{_substep.__file__} was built from another version of {SRC.name}: the world runs its numpy "
                      "step (slower) until it is rebuilt (`make setup` or `pip install -e .`)", stacklevel=2)
        return None
    return _substep


core = _load_core()  # None: every Substeps made from here on runs numpy

class Substeps:
    """Buffers and per-control-step parameters for ``Simulator`` (B drones). ``W`` (4, B) rad/s holds the rotor
    speeds (``Simulator.rotor_speed`` is its transpose). With the C++ kernel (``core``) ``native`` is True and
    ``native_step`` runs a substep; else ``rate_loop`` / ``speed_command`` and ``wrench`` do, in numpy.

    qvel (B, 6), xmat (B, 9), xfrc (B, 6): MuJoCo's views; vi (4, B): the aero model's induced-velocity state."""

    def __init__(self, num_drones: int, substeps: int, qvel: np.ndarray, xmat: np.ndarray, xfrc: np.ndarray,
                 vi: np.ndarray):
        B, S = num_drones, substeps
        z = np.zeros
        self.B, self.S = B, S
        self.W = z((4, B))  # rotor speeds, rad/s (state)
        self.CMD = z((S, 4, B))  # this control step's command per substep
        self.X = z((8, B))  # v world (m/s), omega body (rad/s), omega x, y again (rolled views for the cross product)
        self.WR = z((S, 4, B))  # the rate loop's wrench per substep: [m c (N), tau (N m)]
        self.JW = z((5, B))  # J omega, x and y again
        self.T3, self.C3 = z((3, B)), z((3, B))
        self.WC, self.GAP, self.M = z((4, B)), z((4, B)), z((4, B))  # speed command, lag gap, mean speed
        self.R = z((3, 3, B))  # body -> world, R[i, j]
        self.R9 = self.R.reshape(9, B)
        self.TMP33, self.VB = z((3, 3, B)), z((3, B))  # v_body = R^T v
        self.HXY, self.HZ2, self.HZ, self.VE = z((2, 4, B)), z((2, 4, B)), z((4, B)), z((4, B))
        self.A4 = [z((4, B)) for _ in range(10)]  # the inflow model's temporaries
        self.P4 = z((8, 4, B))  # lag decay, lag mean factor, k, omega_max, B0, C1, vh, inflow_scale
        self.decay4, self.mean4, self.k4, self.omax4, self.b04, self.c14, self.vh4, self.scale4 = self.P4
        self.TH = z((4, B))  # rotor thrusts, N
        self.ZB = z((3, B))  # [0, 0, total thrust]
        self.L3, self.A3, self.H2, self.HS = z((3, B)), z((3, B)), z((2, B)), z(B)
        self.FT = z((2, 3, B))  # body force (N), body torque (N m)
        self.TMP2, self.FW = z((2, 3, 3, B)), z((2, 3, B))  # world force, world torque
        self.native = core is not None
        if self.native:
            self.NP, self.NC = z((NATIVE_ROWS, B)), z(NATIVE_CONSTS)
            self.kernel = core.Kernel(qvel, xmat, xfrc, self.W, vi, self.WC, self.CMD, self.FT[0], self.NP, self.NC)
        self.native_now = self.native  # this control step's (prepare)

    # ------------------------------------------------------------------ per control step
    def prepare(self, sim, fuse_loop: bool) -> None:
        """Lay out the parameters for this control step's substeps (the C++ kernel's or the numpy step's)."""
        if self.native:
            self._prepare_native(sim, fuse_loop)
        else:
            self._prepare_numpy(sim, fuse_loop)

    def _prepare_native(self, sim, fuse_loop: bool) -> None:
        """Fill the C++ kernel's parameter rows ``NP`` (25, B) and constants ``NC`` (40,) and its ``flags``."""
        a, c, dt, P, C = sim.aero, sim.ctrl, sim.physics_dt, self.NP, self.NC
        t = a.terms
        if fuse_loop and not np.all(c.alloc_inv_T == c.alloc_inv_T[0]):  # per-drone allocations: numpy's einsum
            self.native_now = False
            self._prepare_numpy(sim, fuse_loop)
            return
        self.native_now = True
        P[0] = np.exp(-dt / a.tau)  # RotorAero.motor_step's exact lag over dt
        P[1] = (a.tau / dt) * (1.0 - P[0])
        P[2], P[3] = a.k, a.omega_max
        flags = (FUSE_LOOP * fuse_loop | INFLOW * t.inflow | DRAG_LIN * t.drag_linear | DRAG_QUAD * t.drag_quadratic
                 | H_FORCE * t.h_force)
        if t.inflow:
            P[4], P[5], P[6] = a.rotor.constants(a.k)
            if np.any(a.inflow_scale != 1.0):
                flags |= BLEND
                P[7] = a.inflow_scale
            C[1:4] = a.rotor.R, a.rotor.two_rho_a, a.rotor.MU_MAX
        P[8:11], P[11:14] = a.drag_lin.T, a.drag_quad.T
        P[14], P[15] = a.h_force, a.kappa
        C[0] = a.k_nominal
        C[4:8], C[8:12] = a.r[:, 0], a.r[:, 1]
        C[12:24] = a._torque_arms.T.ravel()
        if not fuse_loop:  # another rate loop's thrusts become speed commands in numpy (speed_command)
            self.k_nominal = a.k_nominal
            np.copyto(self.omax4, a.omega_max)
        else:
            P[16:19], P[19:22] = c.inertia.T, (c.inertia * c.gain).T
            P[22], P[23], P[24] = c.mass, np.maximum(c.thrust_min, 0.0), c.thrust_max
            C[24:40] = c.alloc_inv_T[0].T.ravel()
        self.flags = flags

    def native_step(self, s: int, aero) -> None:
        """Substep ``s`` in C++ (from ``CMD[s]`` with our rate loop, else from ``WC``), warm-starting the inflow
        model once it has a state."""
        self.kernel.step(s, self.flags | WARM * aero._vi_on)
        if self.flags & INFLOW:
            aero._vi_on = True

    def _prepare_numpy(self, sim, fuse_loop: bool) -> None:
        """Lay out the current (possibly randomized) parameters of the plant and, ``fuse_loop`` (our P rate loop,
        ``RateController``), of the rate loop for B drones."""
        a, c, dt = sim.aero, sim.ctrl, sim.physics_dt
        P4 = self.P4  # per-drone (B,) parameters tiled over the 4 rotors: same-shape operands are the cheapest
        decay = np.exp(-dt / a.tau)  # RotorAero.motor_step's exact lag over dt
        np.copyto(P4[0], decay)
        np.copyto(P4[1], (a.tau / dt) * (1.0 - decay))
        np.copyto(P4[2], a.k)
        np.copyto(P4[3], a.omega_max)
        self.k_nominal = a.k_nominal
        self.terms = a.terms
        if a.terms.inflow:
            for i, v in enumerate(a.rotor.constants(a.k)):  # B0, C1, vh
                np.copyto(P4[4 + i], v)
            self.blend = bool(np.any(a.inflow_scale != 1.0))
            if self.blend:
                np.copyto(P4[7], a.inflow_scale)
            self.radius, self.two_rho_a, self.mu_max = a.rotor.R, a.rotor.two_rho_a, a.rotor.MU_MAX
            r = a.r
            self.rxy = np.stack([-r[:, 1], r[:, 0]])[:, :, None]  # (2, 4, 1): hub x += -r_y w_z, hub y += r_x w_z
            self.rz = np.stack([r[:, 1], -r[:, 0]])[:, :, None]  # hub z += r_y w_x - r_x w_y
        self.drag_lin, self.drag_quad = a.drag_lin.T.copy(), a.drag_quad.T.copy()
        self.h_force, self.kappa = a.h_force, a.kappa
        self.arms_T = np.ascontiguousarray(a._torque_arms.T)  # (3, 4)
        self.fused_loop = fuse_loop
        if fuse_loop:
            self.J, self.JK = c.inertia.T.copy(), (c.inertia * c.gain).T.copy()
            self.mass = c.mass
            ainv = c.alloc_inv_T
            self.alloc = ainv[0].T.copy() if np.all(ainv == ainv[0]) else None  # (4, 4) f = A^-1 wrench
            self.alloc_T = None if self.alloc is not None else ainv
            self.lo, self.hi = np.maximum(c.thrust_min, 0.0), c.thrust_max  # >= 0: speed_for_thrust's max(f, 0)

    def read_state(self, qvel: np.ndarray, xmat: np.ndarray) -> None:
        """MuJoCo's (B, 6) qvel and (B, 9) body rotations (``xmat``, of the current qpos: after ``mj_step1``) ->
        the component-major ``X`` and ``R``."""
        X = self.X
        np.copyto(X[:6], qvel.T)
        np.copyto(X[6:], X[3:5])
        np.copyto(self.R9, xmat.T)

    # ------------------------------------------------------------------ rate loop -> speed command
    def rate_loop(self, s: int, cmd: np.ndarray) -> None:
        """Our P rate loop + allocation + ESC map for substep ``s``; cmd (4, B) [c, omega_cmd]; ``WR[s, 0]`` must
        hold m c already (``mass_c``). Writes the speed command ``WC`` (4, B) rad/s."""
        X, JW, T3, C3, wr = self.X, self.JW, self.T3, self.C3, self.WR[s]
        np.multiply(self.J, X[3:6], out=JW[:3])
        np.copyto(JW[3:], JW[:2])
        np.subtract(cmd[1:], X[3:6], out=T3)
        T3 *= self.JK  # J K (omega_cmd - omega)
        np.multiply(X[4:7], JW[2:5], out=C3)  # omega x J omega with rolled rows: a1 b2 - a2 b1, ...
        np.multiply(X[5:8], JW[1:4], out=wr[1:])
        np.subtract(C3, wr[1:], out=C3)
        np.add(T3, C3, out=wr[1:])
        F = self.WC
        if self.alloc is not None:
            np.matmul(self.alloc, wr, out=F)
        else:
            F[:] = np.einsum("ib,bij->jb", wr, self.alloc_T)
        np.maximum(F, self.lo, out=F)
        np.minimum(F, self.hi, out=F)
        self._speed(F)

    def mass_c(self, cmds: np.ndarray) -> None:
        """m c (N) of every substep's command at once: cmds (S, 4, B)."""
        np.multiply(self.mass, cmds[:, 0], out=self.WR[:, 0])

    def speed_command(self, thrust: np.ndarray) -> None:
        """Another rate loop's rotor thrusts (B, 4) N -> ``WC`` (RotorAero.speed_for_thrust)."""
        np.maximum(thrust.T, 0.0, out=self.WC)
        self._speed(self.WC)

    def _speed(self, F: np.ndarray) -> None:
        F /= self.k_nominal
        np.sqrt(F, out=F)
        np.minimum(F, self.omax4, out=F)

    # ------------------------------------------------------------------ plant
    def wrench(self, aero) -> None:
        """Motor lag from ``WC``, then body -> world wrench into ``FW`` (2, 3, B) for the state read last."""
        W, WC, GAP, M = self.W, self.WC, self.GAP, self.M
        np.subtract(W, WC, out=GAP)
        np.multiply(GAP, self.decay4, out=W)
        W += WC  # end-of-step speed
        np.multiply(GAP, self.mean4, out=M)
        M += WC  # step-averaged speed: the forces' (RotorAero.motor_step)
        VB, X = self.VB, self.X
        np.multiply(self.R, X[:3, None, :], out=self.TMP33)
        np.add.reduce(self.TMP33, axis=0, out=VB)  # v_body_j = sum_i v_i R_ij
        TH = self.TH
        if self.terms.inflow:
            self._inflow(aero)
        else:
            np.multiply(M, M, out=TH)
            TH *= self.k4
        FB, TB, ZB = self.FT[0], self.FT[1], self.ZB
        np.add.reduce(TH, axis=0, out=ZB[2])
        if self.terms.drag_linear:
            np.multiply(self.drag_lin, VB, out=self.L3)
            np.subtract(ZB, self.L3, out=FB)
        else:
            np.copyto(FB, ZB)
        if self.terms.drag_quadratic:
            A3 = self.A3
            np.abs(VB, out=A3)
            A3 *= self.drag_quad
            A3 *= VB
            FB -= A3
        if self.terms.h_force:
            np.add.reduce(M, axis=0, out=self.HS)
            self.HS *= self.h_force
            np.multiply(VB[:2], self.HS, out=self.H2)
            FB[:2] -= self.H2
        np.matmul(self.arms_T, TH, out=TB)  # roll = sum f y, pitch = -sum f x, yaw / kappa = sum s f
        TB[2] *= self.kappa
        np.multiply(self.R[None], self.FT[:, None], out=self.TMP2)
        np.add.reduce(self.TMP2, axis=2, out=self.FW)  # R @ force, R @ torque

    def _inflow(self, aero) -> None:
        """Rotor thrusts ``TH`` (4, B) of the inflow model (RotorInflow.thrust, warm-started from and updating
        ``aero``'s induced velocities), blended with the static map where ``inflow_scale`` != 1."""
        X, VB, M, HXY, HZ2, HZ, VE, TH = self.X, self.VB, self.M, self.HXY, self.HZ2, self.HZ, self.VE, self.TH
        mu2, MM, BL, C1W, VHW, VE2, UB, NC, LDG, U = self.A4
        np.multiply(self.rxy, X[5], out=HXY)  # hub velocities v_b + omega x r_i (r_z = 0)
        HXY += VB[:2, None, :]
        np.multiply(self.rz, X[3:5, None, :], out=HZ2)
        np.add(HZ2[0], VB[2], out=HZ)
        HZ += HZ2[1]
        np.multiply(HXY, HXY, out=HXY)  # (the hub x, y speeds are needed only through v_e)
        np.add(HXY[0], HXY[1], out=VE)
        np.sqrt(VE, out=VE)
        np.multiply(M, self.radius, out=mu2)
        mu2 += 1e-9
        np.divide(VE, mu2, out=mu2)
        np.minimum(mu2, self.mu_max, out=mu2)
        np.multiply(mu2, mu2, out=mu2)
        np.multiply(M, M, out=MM)
        np.multiply(MM, self.b04, out=BL)
        mu2 *= 1.5
        mu2 += 1.0
        BL *= mu2  # blade-element thrust
        np.multiply(self.c14, M, out=C1W)
        np.multiply(self.vh4, M, out=VHW)
        VI = aero._vi
        if aero._vi_on:
            iterations = 1
        else:  # no warm start yet: from the hover value, as RotorInflow.thrust does
            iterations = 4
            np.copyto(VI, VHW)
        np.multiply(VE, VE, out=VE2)
        VE2 += 1e-12
        np.multiply(VHW, 4.0, out=UB)
        UB += 1e-6
        np.negative(C1W, out=NC)
        np.subtract(NC, 1e-9, out=LDG)
        tra = self.two_rho_a
        g, dg, s = TH, self.GAP, VHW  # free buffers now (the lag gap and vh_w are spent)
        for _ in range(iterations):  # Newton on v_i, kept in [0, 4 v_h] with a slope no flatter than -c1 Omega
            np.add(VI, HZ, out=U)
            np.multiply(U, U, out=s)
            s += VE2
            np.sqrt(s, out=s)
            np.multiply(C1W, U, out=g)
            np.subtract(BL, g, out=g)
            np.multiply(VI, tra, out=dg)
            dg *= s
            g -= dg  # momentum-theory residual
            np.multiply(VI, U, out=dg)
            dg /= s
            dg += s
            dg *= tra
            np.subtract(NC, dg, out=dg)
            np.minimum(dg, LDG, out=dg)
            g /= dg
            VI -= g
            np.maximum(VI, 0.0, out=VI)
            np.minimum(VI, UB, out=VI)
        aero._vi_on = True
        np.add(VI, HZ, out=U)
        U *= C1W
        np.subtract(BL, U, out=TH)
        np.maximum(TH, 0.0, out=TH)
        if self.blend:  # T = k W^2 + s (T_inflow - k W^2)
            MM *= self.k4
            TH -= MM
            TH *= self.scale4
            TH += MM
