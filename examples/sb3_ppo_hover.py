"""Stable-Baselines3 PPO on quadrace's batched world (the hover task), then scored by ``quadrace eval``'s harness.

    pip install 'quadrace[sb3]'
    python examples/sb3_ppo_hover.py --steps 200000 --out runs/sb3_hover
    quadrace eval --sb3 runs/sb3_hover/model.zip --sb3-normalize runs/sb3_hover/vecnormalize.pkl --track hover

All drones live in one ``QuadRaceVectorEnv`` (one MuJoCo world, stepped together) behind the SB3 ``VecEnv``
adapter ``quadrace.sb3_vec_env.QuadRaceSB3VecEnv``: actions in [-1, 1]^4 (0 = hover, ``quadrace.action_map``),
episode and success infos as SB3's logger reads them. ``VecNormalize`` normalizes observations and rewards in
training (SB3's usual PPO recipe); its statistics are saved next to the model so the evaluation sees observations
as the policy did. The evaluation is ``acmpc.sb3_policy.evaluate_sb3``, what ``quadrace eval --sb3`` runs: the same
starts, episodes and metrics as our own policies.

The default step count is a quick demonstration of the plumbing, not a trained hover policy.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=50_000, help="SB3 timesteps (drone steps, all drones) [50000]")
    p.add_argument("--drones", type=int, default=64, help="drones in the batched world (SB3's n_envs) [64]")
    p.add_argument("--n-steps", type=int, default=64, help="PPO rollout length per drone [64]")
    p.add_argument("--batch-size", type=int, default=1024, help="PPO minibatch size [1024]")
    p.add_argument("--model", default="nominal", choices=["nominal", "realistic"], help="simulator [nominal]")
    p.add_argument("--episodes", type=int, default=64, help="evaluation episodes [64]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/sb3_ppo_hover", help="folder for model.zip and vecnormalize.pkl")
    p.add_argument("--tensorboard", default=None, help="SB3's TensorBoard log folder [none]")
    p.add_argument("--quiet", action="store_true", help="no SB3 progress table")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    """Train, save, evaluate; returns the evaluation summary (``quadrace eval --json``'s keys)."""
    args = parse_args(argv)
    from quadrace.extras import import_extra

    sb3 = import_extra("stable_baselines3", "examples/sb3_ppo_hover.py")
    from stable_baselines3.common.vec_env import VecNormalize

    from acmpc.evaluate import format_summary
    from acmpc.sb3_policy import evaluate_sb3
    from quadrace.env import QuadRaceVectorEnv
    from quadrace.sb3_vec_env import QuadRaceSB3VecEnv

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = QuadRaceVectorEnv("hover", args.drones, args.model, seed=args.seed)
    venv = VecNormalize(QuadRaceSB3VecEnv(world))  # normalized actions: the adapter's default
    batch = min(args.batch_size, args.n_steps * args.drones)  # a minibatch no larger than one rollout
    model = sb3.PPO("MlpPolicy", venv, n_steps=args.n_steps, batch_size=batch, seed=args.seed, device="cpu",
                    verbose=0 if args.quiet else 1, tensorboard_log=args.tensorboard)
    model.learn(total_timesteps=args.steps)
    model.save(out / "model.zip")
    venv.save(str(out / "vecnormalize.pkl"))
    summary = evaluate_sb3(out / "model.zip", "hover", episodes=args.episodes, aero=args.model, seed=12345,
                           vecnormalize=out / "vecnormalize.pkl")
    (out / "eval_sb3.json").write_text(json.dumps(summary, indent=1, default=str))
    print(format_summary(summary))
    return summary


if __name__ == "__main__":
    main()
