"""Where an AC-MPC update's KL comes from: per-minibatch records of one PPO update from a saved run.

``python -m acmpc.studies.kl_sources RUN COPY --pre 11 [--squash clip]`` copies the run folder ``RUN`` to
``COPY``, resumes it there, trains ``--pre`` iterations, then rolls out once and records the next update minibatch
by minibatch (JSON lines on stdout): approx KL, the smallest / largest ratio, and for the samples that moved most
the rollout policy's and the current policy's action means. A sample is at the "edge" when some axis of its
rollout action mean has |a| >= 0.99. ``--squash`` switches the action distribution of the resumed policy before
that last iteration (the deterministic action is the same for every distribution, so the comparison starts from
the same policy). A diagnostic of docs/training.md ("Why AC-MPC does not use tanh"); nothing here trains a policy
that is kept.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys

import torch

import acmpc.ppo as ppo
from acmpc.config import TrainConfig
from acmpc.distributions import SQUASHES


def record_update(tr: ppo.Trainer) -> tuple[dict[str, float], list[dict[str, object]]]:
    """One rollout + update of ``tr`` with per-minibatch records; returns (update result, records)."""
    buf, _, _ = tr.rollout()
    n = buf.rewards.size
    with torch.no_grad():
        u_init = torch.as_tensor(buf.u_init.transpose(1, 0, 2, 3).reshape(tr.cfg.horizon, n, -1))
        old = tr.agent.actor(torch.as_tensor(buf.obs.reshape(n, -1)), torch.as_tensor(buf.x0.reshape(n, -1)), u_init)
        old_loc = tr.agent.dist(old).base.loc.clone()
    sigma = tr.agent.log_std.detach().exp().clone()
    mb = min(tr.cfg.minibatch_size, n)
    schedule = []
    for _ in range(tr.cfg.epochs):
        perm = torch.randperm(n)
        schedule.append([perm[s : s + mb] for s in range(0, n - mb + 1, mb)])
    order = [idx for epoch in schedule for idx in epoch]
    captured: dict[str, torch.Tensor] = {}
    records: list[dict[str, object]] = []
    dist, loss = tr.agent.dist, ppo.ppo_policy_loss

    def capturing_dist(out):
        d = dist(out)
        captured["loc"], captured["mean"] = d.base.loc.detach(), out.mean.detach()
        return d

    def recording_loss(logp_new, logp_old, adv, clip):
        idx = order[len(records)]
        log_ratio = (logp_new - logp_old).detach()
        kl = (log_ratio.exp() - 1.0) - log_ratio
        moved = ((captured["loc"] - old_loc[idx]).abs() / sigma).max(-1).values  # location shift in sigmas
        edge = (old.mean[idx].abs() >= 0.99).any(-1)
        w = int(moved.argmax())
        records.append({
            "minibatch": len(records), "kl": float(kl.mean()), "ratio_min": float(log_ratio.exp().min()),
            "ratio_max": float(log_ratio.exp().max()), "edge_share": float(edge.float().mean()),
            "loc_shift_sigma_max": float(moved.max()), "samples_shift_gt_5_sigma": int((moved > 5).sum()),
            "mean_shift_sigma_max": float(((captured["mean"] - old.mean[idx]).abs() / sigma).max()),
            "most_moved_old_mean": [round(float(v), 3) for v in old.mean[idx][w]],
            "most_moved_new_mean": [round(float(v), 3) for v in captured["mean"][w]]})
        return loss(logp_new, logp_old, adv, clip)

    tr.agent.dist, ppo.ppo_policy_loss = capturing_dist, recording_loss
    try:
        res = tr.update(buf, schedule)
    finally:
        tr.agent.dist, ppo.ppo_policy_loss = dist, loss
    return res, records


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run")
    p.add_argument("copy")
    p.add_argument("--pre", type=int, default=0, help="iterations to train before the recorded one")
    p.add_argument("--squash", choices=SQUASHES, default=None, help="distribution of the recorded iteration")
    a = p.parse_args(argv)
    shutil.rmtree(a.copy, ignore_errors=True)
    shutil.copytree(a.run, a.copy)
    tr = ppo.Trainer(TrainConfig(), a.copy, resume=True, quiet=True)
    for row in tr.train(progress=False, stop_after=a.pre)[-a.pre:] if a.pre else []:
        print(json.dumps({"iteration": row["iteration"], "kl": row["kl"], "kl_max": row["kl_max"]}), flush=True)
    if a.squash:
        tr.agent.actor.squash = a.squash
    res, records = record_update(tr)
    print(json.dumps({"iteration": tr.iteration + 1, "squash": tr.agent.actor.squash, "kl": res["kl"],
                      "kl_max": res["kl_max"], "ratio_min": res["ratio_min"]}), flush=True)
    for r in records:
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    sys.exit(main())
