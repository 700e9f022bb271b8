"""Neural cost maps: an MLP from observations to the MPC's per-stage quadratic cost (mpc.pytorch convention).

For every stage t = 0..N-1 the cost over tau_t = [x_t; u_t] (n = nx + nu) is 0.5 tau^T C_t tau + c_t^T tau.
The network's raw outputs z pass through sigmoids so every parameter is bounded:

- ``diag``:      C_t = diag(q),  q = exp(log q_min + sigmoid(z) (log q_max - log q_min))  in [q_min, q_max]
                 (log-space, so the paper's 0.1 .. 1e5 range is reachable without saturating the sigmoid).
- ``cholesky``:  C_t = D^1/2 (I + M)(I + M)^T D^1/2, M strictly lower triangular with entries in (-1, 1)
                 (2 sigmoid - 1): positive definite since I + M is unit lower triangular.
- ``full``:      C_t = A A^T + q_min I with A = D^1/2 (I + M), M a full matrix with entries in (-1/n, 1/n):
                 positive definite by the q_min I term (Q = A A^T as in the paper's ablation).
- linear term:   c_t = p_t - C_t tau_ref with p_t = p_max (2 sigmoid(z) - 1) in (-p_max, p_max), symmetric
                 around 0, and tau_ref a fixed reference (the actor passes hover at the drone's own position:
                 level attitude, zero velocity and rates, hover thrust). The stage cost is then
                 0.5 (tau - tau_ref)^T C_t (tau - tau_ref) + p_t^T tau + const: with p = 0 the MPC holds hover,
                 so an untrained actor starts stable and learning shifts the targets through p.

Outputs are time-major: q (N, B, n) or C (N, B, n, n), and c (N, B, n).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def mlp(sizes: list[int], out_gain: float = 1.0) -> nn.Sequential:
    """Tanh MLP with orthogonal init (CleanRL style)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_gain if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class CostMap(nn.Module):
    def __init__(self, obs_dim: int, n_tau: int, horizon: int, kind: str = "diag", hidden: list[int] | None = None,
                 q_min: float = 0.1, q_max: float = 1e5, p_max: float = 100.0, tau_ref: torch.Tensor | None = None):
        super().__init__()
        if kind not in ("diag", "cholesky", "full"):
            raise ValueError(f"unknown cost parameterization '{kind}' (diag|cholesky|full)")
        self.kind, self.n, self.N = kind, n_tau, horizon
        self.log_q_min, self.log_q_max, self.q_min, self.p_max = math.log(q_min), math.log(q_max), q_min, p_max
        n = n_tau
        self.n_offdiag = {"diag": 0, "cholesky": n * (n - 1) // 2, "full": n * n}[kind]
        self.per_stage = 2 * n + self.n_offdiag
        self.net = mlp([obs_dim, *(hidden or [512, 512]), horizon * self.per_stage], out_gain=0.01)
        self.register_buffer("tril_idx", torch.tril_indices(n, n, offset=-1), persistent=False)
        ref = torch.zeros(n) if tau_ref is None else torch.as_tensor(tau_ref, dtype=torch.float32).reshape(n)
        self.register_buffer("tau_ref", ref, persistent=False)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (B, obs_dim) -> (C, c): C (N, B, n) diagonal or (N, B, n, n) dense, c (N, B, n)."""
        B, n, N = obs.shape[0], self.n, self.N
        z = self.net(obs).view(B, N, self.per_stage).transpose(0, 1)  # (N, B, per_stage)
        q = torch.exp(self.log_q_min + torch.sigmoid(z[..., :n]) * (self.log_q_max - self.log_q_min))
        p = self.p_max * (2.0 * torch.sigmoid(z[..., n : 2 * n]) - 1.0)
        ref = self.tau_ref.to(obs.dtype)
        if self.kind == "diag":
            return q, p - q * ref
        eye = torch.eye(n, dtype=obs.dtype, device=obs.device)
        sqrt_q = q.sqrt().unsqueeze(-1)  # (N, B, n, 1) = D^1/2 as a row scale
        off = 2.0 * torch.sigmoid(z[..., 2 * n :]) - 1.0
        if self.kind == "cholesky":
            M = torch.zeros(N, B, n, n, dtype=obs.dtype, device=obs.device)
            M[..., self.tril_idx[0], self.tril_idx[1]] = off
            L = sqrt_q * (eye + M)
            C = L @ L.transpose(-1, -2)
        else:
            A = sqrt_q * (eye + off.view(N, B, n, n) / n)
            C = A @ A.transpose(-1, -2) + self.q_min * eye
        return C, p - C @ ref
