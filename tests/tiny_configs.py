"""The tiny training config the trainer tests share: hover, AC-MLP, 8 drones x 20 steps, [16, 16], seconds per run.

Not a test module (no ``test_`` prefix); the test files import it from their own folder (pytest puts it on sys.path)
and fix the fields their checks need with ``functools.partial``; a call's keywords still win.
"""

from __future__ import annotations

from acmpc.config import TrainConfig


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(track="hover", agent="acmlp", drones=8, n_steps=20, minibatch_size=80, epochs=2, iterations=3,
                hidden=[16, 16], checkpoint_every=1, seed=3)
    base.update(kw)
    return TrainConfig(**base)
