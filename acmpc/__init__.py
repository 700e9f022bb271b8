"""acmpc: Actor-Critic MPC. The differentiable MPC layer (dynamics, batched box-constrained iLQR, implicit
gradients) lives in ``acmpc.dynamics``, ``acmpc.solver`` and ``acmpc.implicit``; see docs/mpc.md."""
