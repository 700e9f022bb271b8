"""``quadrace study hessian``: does the critic's curvature predict the learned MPC cost weights?

The claim (AC-MPC paper): the cost map makes the last MPC stage approximate the negative value-to-go, so locally
Q_N ~ -alpha(s) * Hessian(V). Protocol (our choices stated):

1. **Data**: the AC-MPC run flies its training start distribution (deterministic mean action, nominal world, its
   start cube); per control step: observation as the networks see it (normalization frozen at the checkpoint),
   episode id, target gate. Steps within +-3 steps of a gate passage are excluded (the observation jumps there).
2. **Features**: H = J' (d2V/do2) J, the Hessian of V w.r.t. world position and velocity (J = d obs / d(p, v),
   by finite differences of the task's own observation function, exact because the observation is affine in p
   and v), from Hessian-vector products of the critic (torch.func, float64). The critic is a tanh MLP, so the
   Hessian exists everywhere (no smoothing needed; a ReLU critic would need it). X = the 21 upper-triangle
   entries, standardized; also a symlog variant (heavy tails).
3. **Targets**: the scale-free log weights of the last stage, y = log q_j - mean_j log q_j over the 6 position and
   velocity entries (removes the MPC's invariance to a common scale of the cost).
4. **Probe**: ridge regression, lambda by 5-fold cross-validation grouped by episode on the training episodes,
   80/20 split by episode; metric: held-out R^2 per target and their mean, 95 % CI from an episode-block
   bootstrap; Spearman rho between log q_pp and -diag(H_pp).
5. **Controls** (same states, same splits): C0 random features, C1 episode-block shuffled labels (p-value),
   C2 untrained critics (other seeds, same architecture), C3 the state itself (the observation -> y), C4 the
   AC-MLP critic of ``--run acmlp=RUN`` on the same states.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from acmpc.checkpoint import atomic_write_text
from acmpc.studies.cells import open_study, save
from quadrace import ConfigError

POS, VEL = [0, 1, 2], [7, 8, 9]  # entries of tau = [x; u] (x = [p, q, v, omega]) weighted by the cost map
GATE_MARGIN = 3  # steps excluded on each side of a gate passage


# ------------------------------------------------------------------------------------------------ data
def collect(run: str | Path, samples: int, drones: int, seed: int) -> dict[str, np.ndarray]:
    """Fly the run's policy until ``samples`` control steps are recorded (``drones`` at a time, autoreset).

    Returns obs (n, obs_dim) as the networks see them, state (n, 13), episode (n,) ids, gate (n,) target index,
    keep (n,) bool (False within GATE_MARGIN steps of a gate passage or past the end of an episode)."""
    from acmpc.build import load_run, make_env
    from acmpc.controllers import PolicyController
    from quadrace.controller import ControlStates, ControlWorld

    cfg, agent, norm = load_run(run)
    if cfg.agent != "acmpc":
        raise ConfigError(f"--run acmpc={run}: that run is an {cfg.agent} policy; the probe needs AC-MPC's cost map")
    env = make_env(cfg, num_envs=drones, for_eval=True, seed=seed)
    ctl = PolicyController(cfg, agent, norm)
    obs, _ = env.reset(seed=seed)
    ctl.reset(ControlWorld.of_env(env), drones)
    T = int(np.ceil(samples / drones))
    B = drones
    rec_obs = np.zeros((T, B, env.obs_dim))
    rec_state = np.zeros((T, B, 13))
    ep = np.zeros((T, B), dtype=np.int64)
    gate = np.zeros((T, B), dtype=np.int64)
    ep_now, next_id = np.arange(B), B
    active = np.ones(B, dtype=bool)
    for t in range(T):
        rec_obs[t] = norm.normalize(obs) if cfg.normalize_obs else obs
        rec_state[t] = env.mpc_state()
        ep[t], gate[t] = ep_now, env.gate_idx
        obs, _, term, trunc, _ = env.step(ctl.act(ControlStates.of_env(env), active))
        done = term | trunc
        ep_now = np.where(done, np.arange(next_id, next_id + B), ep_now)
        next_id += B
    # a passage between t and t+1 (same episode): exclude t - margin + 1 .. t + margin
    passage = (gate[1:] != gate[:-1]) & (ep[1:] == ep[:-1])
    keep = np.ones((T, B), dtype=bool)
    for t, b in zip(*np.nonzero(passage), strict=True):
        keep[max(0, t - GATE_MARGIN + 1): t + GATE_MARGIN + 1, b] = False
    flat = lambda a: a.reshape(T * B, *a.shape[2:])[:samples]  # noqa: E731
    return {"obs": flat(rec_obs), "state": flat(rec_state), "episode": flat(ep), "gate": flat(gate),
            "keep": flat(keep), "normalize_obs": cfg.normalize_obs, "norm_std": np.sqrt(norm.var + 1e-8),
            "track": cfg.track}


def obs_jacobian(run: str | Path, data: dict[str, np.ndarray]) -> np.ndarray:
    """(n, obs_dim, 6) d obs / d(p, v) as the networks see the observation (normalization included), by finite
    differences of the task's observation (h = 1 m, 1 m/s: exact for an observation affine in p and v)."""
    from acmpc.build import load_run, make_env
    from quadrace.rotations import quat_to_matrix

    cfg, _, _ = load_run(run)
    env = make_env(cfg, num_envs=1, for_eval=True)
    s = data["state"]
    p, R, v, w = s[:, :3], quat_to_matrix(s[:, 3:7]), s[:, 7:10], s[:, 10:13]
    g = data["gate"]
    base = env.task.observation(g, p, R, v, w).astype(np.float64)
    cols = []
    for k in range(6):
        d = np.zeros((len(s), 3))
        d[:, k % 3] = 1.0
        o = env.task.observation(g, p + d, R, v, w) if k < 3 else env.task.observation(g, p, R, v + d, w)
        cols.append(o.astype(np.float64) - base)
    J = np.stack(cols, axis=-1)
    if data["normalize_obs"]:
        J = J / data["norm_std"][None, :, None]
    return J


# ------------------------------------------------------------------------------------------------ features
def value_hessians(critic: torch.nn.Module, obs: np.ndarray, J: np.ndarray, batch: int = 4096) -> np.ndarray:
    """(n, 6, 6) J' (d2 V / d obs2) J for a critic mapping (obs_dim,) -> scalar, float64, via Hessian-vector
    products (jvp of grad) along the 6 columns of J."""
    from torch.func import grad, jvp, vmap

    net = _double_copy(critic)

    def V(o):
        return net(o).reshape(())

    def hvp_cols(o, Jo):  # Jo (obs_dim, 6) -> (obs_dim, 6) = Hess(V)(o) @ Jo
        return vmap(lambda col: jvp(grad(V), (o,), (col,))[1], in_dims=1, out_dims=1)(Jo)

    out = []
    for i in range(0, len(obs), batch):
        o = torch.as_tensor(obs[i: i + batch], dtype=torch.float64)
        Jt = torch.as_tensor(J[i: i + batch], dtype=torch.float64)
        with torch.no_grad():
            HJ = vmap(hvp_cols)(o, Jt)
        out.append(torch.einsum("bok,bol->bkl", Jt, HJ).numpy())
    return np.concatenate(out)


def _double_copy(module: torch.nn.Module) -> torch.nn.Module:
    import copy

    return copy.deepcopy(module).double().eval()


UPPER = np.triu_indices(6)


def features(H: np.ndarray, symlog: bool = False) -> np.ndarray:
    """(n, 21) upper-triangle entries of H; ``symlog``: sign * log(1 + |h| / h0) with h0 the median |h|."""
    X = H[:, UPPER[0], UPPER[1]]
    if symlog:
        h0 = np.median(np.abs(X), axis=0) + 1e-12
        X = np.sign(X) * np.log1p(np.abs(X) / h0)
    return X


def cost_targets(actor, obs: np.ndarray, batch: int = 8192) -> tuple[np.ndarray, np.ndarray, float]:
    """(y (n, 6) centred log weights of the last stage's position/velocity entries, log q (n, 6), fraction of
    those weights within 1 % (in log range) of the cost map's bounds)."""
    cm = actor.costmap
    logq = []
    with torch.no_grad():
        for i in range(0, len(obs), batch):
            C, _ = cm(torch.as_tensor(obs[i: i + batch], dtype=torch.float32))
            if C.dim() == 4:  # dense cost maps: their diagonal
                C = torch.diagonal(C, dim1=-2, dim2=-1)
            logq.append(torch.log(C[-1][:, POS + VEL]).double().numpy())
    lq = np.concatenate(logq)
    span = cm.log_q_max - cm.log_q_min
    sat = float(np.mean((lq - cm.log_q_min < 0.01 * span) | (cm.log_q_max - lq < 0.01 * span)))
    return lq - lq.mean(axis=1, keepdims=True), lq, sat


# ------------------------------------------------------------------------------------------------ probe
def _ridge_fit(X: np.ndarray, y: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray]:
    mx, my = X.mean(0), y.mean(0)
    Xc = X - mx
    W = np.linalg.solve(Xc.T @ Xc + lam * len(X) * np.eye(X.shape[1]), Xc.T @ (y - my))
    return W, my - mx @ W


def _r2(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    return 1.0 - ((y - yhat) ** 2).sum(0) / np.maximum(((y - y.mean(0)) ** 2).sum(0), 1e-300)


def episode_split(groups: np.ndarray, seed: int, test_frac: float = 0.2) -> np.ndarray:
    """Boolean test mask: a random ``test_frac`` of the episodes (never a split inside an episode)."""
    eps = np.unique(groups)
    rng = np.random.default_rng(seed)
    test_eps = rng.choice(eps, size=max(1, int(round(test_frac * len(eps)))), replace=False)
    return np.isin(groups, test_eps)


def probe(X: np.ndarray, y: np.ndarray, groups: np.ndarray, test: np.ndarray, seed: int = 0,
          lams: tuple[float, ...] = tuple(10.0 ** np.arange(-6, 3)), boot: int = 1000) -> dict[str, Any]:
    """Ridge probe y ~ X: lambda by 5-fold CV grouped by episode on the training rows, fit on them, held-out R^2
    per target and mean, 95 % CI of the mean from ``boot`` episode-block bootstrap resamples of the test rows."""
    tr = ~test
    sd = X[tr].std(0)
    sd[sd == 0] = 1.0
    Xs = (X - X[tr].mean(0)) / sd
    rng = np.random.default_rng(seed)
    eps = np.unique(groups[tr])
    fold_of = dict(zip(eps, rng.permutation(len(eps)) % 5, strict=True))
    folds = np.array([fold_of[g] for g in groups[tr]])
    Xtr, ytr = Xs[tr], y[tr]
    cv = []
    for lam in lams:
        err = 0.0
        for f in range(5):
            W, b = _ridge_fit(Xtr[folds != f], ytr[folds != f], lam)
            err += float(((ytr[folds == f] - Xtr[folds == f] @ W - b) ** 2).sum())
        cv.append(err)
    lam = lams[int(np.argmin(cv))]
    W, b = _ridge_fit(Xtr, ytr, lam)
    yhat = Xs[test] @ W + b
    r2 = _r2(y[test], yhat)
    test_groups = groups[test]
    uniq = np.unique(test_groups)
    rows_of = [np.flatnonzero(test_groups == g) for g in uniq]
    means = []
    for _ in range(boot):
        pick = np.concatenate([rows_of[i] for i in rng.integers(0, len(uniq), len(uniq))])
        means.append(float(_r2(y[test][pick], yhat[pick]).mean()))
    lo, hi = (np.percentile(means, [2.5, 97.5]) if boot else (np.nan, np.nan))
    return {"r2": r2.tolist(), "r2_mean": float(r2.mean()), "ci95": [float(lo), float(hi)], "lambda": float(lam),
            "n_train": int(tr.sum()), "n_test": int(test.sum())}


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def shuffled_null(X: np.ndarray, y: np.ndarray, groups: np.ndarray, test: np.ndarray, n: int,
                  seed: int) -> list[float]:
    """Mean held-out R^2 with the labels permuted by episode blocks (whole episodes' labels moved together,
    truncated/padded to the receiving episode's length by cycling), ``n`` times."""
    rng = np.random.default_rng(seed)
    eps = np.unique(groups)
    rows = [np.flatnonzero(groups == g) for g in eps]
    out = []
    for _ in range(n):
        perm = rng.permutation(len(eps))
        ys = np.empty_like(y)
        for dst, src in zip(rows, (rows[i] for i in perm), strict=True):
            ys[dst] = y[src[np.arange(len(dst)) % len(src)]]
        out.append(probe(X, ys, groups, test, seed=seed, boot=0)["r2_mean"])
    return out


# ------------------------------------------------------------------------------------------------ study
def run_hessian(out: str | Path, runs: dict[str, str], samples: int = 2**16, drones: int = 64, seed: int = 0,
                random_critics: int = 5, shuffles: int = 200, boot: int = 1000, fresh: bool = False,
                log=print) -> dict[str, Any]:
    from acmpc.build import load_run, make_agent, make_env

    if "acmpc" not in runs:
        raise ConfigError("study hessian needs --run acmpc=RUN (an AC-MPC run: its cost map is the target); "
                          "--run acmlp=RUN adds the AC-MLP critic control")
    settings = {"runs": runs, "samples": samples, "drones": drones, "seed": seed, "random_critics": random_critics,
                "shuffles": shuffles, "boot": boot}
    path, res = open_study(out, "hessian", settings, fresh=fresh)
    cells = res["cells"]
    log(f"collecting {samples} control steps of {runs['acmpc']} ({drones} drones) ...")
    data = collect(runs["acmpc"], samples, drones, seed)
    keep = data["keep"]
    obs, groups = data["obs"][keep], data["episode"][keep]
    test = episode_split(groups, seed)
    J = obs_jacobian(runs["acmpc"], data)[keep]
    cfg, agent, _ = load_run(runs["acmpc"])
    y, logq, sat = cost_targets(agent.actor, obs)
    res["data"] = {"samples": int(len(keep)), "excluded_near_gates": int((~keep).sum()), "used": int(keep.sum()),
                   "episodes": int(len(np.unique(groups))), "saturated_fraction": sat, "track": data["track"],
                   "normalize_obs": bool(data["normalize_obs"]),
                   "critic_activation": sorted({type(m).__name__ for m in agent.critic.modules()
                                                if not isinstance(m, (torch.nn.Sequential, torch.nn.Linear))})}

    computed: dict[str, np.ndarray] = {}  # Hessians of this process (the shuffled null reuses the trained one)

    def critic_cell(name: str, critic) -> None:
        if name in cells:
            return
        log(f"  probe: {name}")
        H = computed[name] = value_hessians(critic, obs, J)
        cell = {"features": probe(features(H), y, groups, test, seed, boot=boot),
                "features_symlog": probe(features(H, symlog=True), y, groups, test, seed, boot=boot),
                "spearman_q_vs_minus_h": [spearman(logq[:, k], -H[:, k, k]) for k in range(6)]}
        cells[name] = cell
        save(path, res)

    critic_cell("trained", agent.critic)
    if "acmlp" in runs:
        mlp_cfg, mlp_agent, _ = load_run(runs["acmlp"])
        if mlp_cfg.normalize_obs or cfg.normalize_obs:  # the states are fed as the AC-MPC run's networks see them
            raise ConfigError(f"--run acmlp={runs['acmlp']}: the AC-MLP critic control reads the AC-MPC run's "
                              f"observations as they are; it needs both runs on raw observations (normalize_obs: "
                              f"acmpc {cfg.normalize_obs}, acmlp {mlp_cfg.normalize_obs})")
        critic_cell("acmlp_critic", mlp_agent.critic)
    env = make_env(cfg, num_envs=1, for_eval=True)
    for k in range(random_critics):
        torch.manual_seed(10_000 + k)
        critic_cell(f"untrained_{k}", make_agent(cfg, env).critic)
    if "random_features" not in cells:
        X0 = np.random.default_rng(seed).standard_normal((len(y), 21))
        cells["random_features"] = {"features": probe(X0, y, groups, test, seed, boot=boot)}
    if "state_only" not in cells:
        cells["state_only"] = {"features": probe(obs, y, groups, test, seed, boot=boot)}
    if "shuffled" not in cells:
        log(f"  shuffled-label null ({shuffles} permutations)")
        H = computed["trained"] if "trained" in computed else value_hessians(agent.critic, obs, J)
        null = shuffled_null(features(H), y, groups, test, shuffles, seed)
        real = cells["trained"]["features"]["r2_mean"]
        cells["shuffled"] = {"null_r2_mean": null, "p_value": float((1 + sum(v >= real for v in null))
                                                                     / (1 + len(null)))}
    save(path, res)
    res["markdown"] = format_table(res)
    atomic_write_text(Path(out) / "hessian.md", res["markdown"] + "\n")
    save(path, res)
    return res


def format_table(res: dict[str, Any]) -> str:
    c, d = res["cells"], res["data"]
    names = ["pos x", "pos y", "pos z", "vel x", "vel y", "vel z"]
    lines = ["| features | held-out R^2 (mean, 95 % CI) | per target (" + ", ".join(names) + ") | lambda |",
             "|---|---|---|---|"]

    def row(label: str, r: dict) -> str:
        return (f"| {label} | {r['r2_mean']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] | "
                + ", ".join(f"{v:.2f}" for v in r["r2"]) + f" | {r['lambda']:.0e} |")

    lines.append(row("Hessian of the trained critic", c["trained"]["features"]))
    lines.append(row("  same, symlog features", c["trained"]["features_symlog"]))
    if "acmlp_critic" in c:
        lines.append(row("C4: Hessian of the AC-MLP critic", c["acmlp_critic"]["features"]))
    unt = [v["features"] for k, v in c.items() if k.startswith("untrained_")]
    if unt:
        lines.append(f"| C2: Hessians of {len(unt)} untrained critics | "
                     + " / ".join(f"{u['r2_mean']:.3f}" for u in unt) + " | | |")
    lines.append(row("C0: random features", c["random_features"]["features"]))
    lines.append(row("C3: the observation itself (36)", c["state_only"]["features"]))
    sh = c["shuffled"]
    lines.append(f"| C1: shuffled labels (episode blocks, {len(sh['null_r2_mean'])}x) | null mean "
                 f"{np.mean(sh['null_r2_mean']):.3f}, max {np.max(sh['null_r2_mean']):.3f}; p = {sh['p_value']:.3g}"
                 " | | |")
    rho = c["trained"]["spearman_q_vs_minus_h"]
    lines.append("")
    lines.append(f"{d['used']} control steps of {d['episodes']} episodes on '{d['track']}' ({d['excluded_near_gates']} "
                 f"within {GATE_MARGIN} steps of a gate passage excluded); targets: centred log cost weights of the "
                 f"last MPC stage (position, velocity); {100 * d['saturated_fraction']:.1f} % of those weights within "
                 f"1 % of the cost map's bounds. Spearman rho(log q, -H) per entry: "
                 + ", ".join(f"{v:+.2f}" for v in rho) + ".")
    return "\n".join(lines)
