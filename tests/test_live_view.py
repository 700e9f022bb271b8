"""`quadrace view --policy`: the live session (stepping, keys, speed, episode reports) without a window."""

import numpy as np
import pytest
from click.testing import CliRunner

from acmpc.config import TrainConfig
from acmpc.evaluate import controller_setup
from acmpc.live_view import KEY_BACKSPACE, KEY_SPACE, KEYS_FASTER, KEYS_SLOWER, LiveSession
from acmpc.ppo import Trainer


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "run"
    cfg = TrainConfig(track="hover", agent="acmlp", drones=8, n_steps=10, minibatch_size=80, epochs=1, iterations=1,
                      hidden=[16, 16], seed=1, eval_episodes=0)
    Trainer(cfg, out, quiet=True).train(progress=False)
    return out


def _session(run, lines):
    setup = controller_setup("acmlp", run=run)
    return LiveSession(setup.env(1, 4), setup.controller, seed=4, echo=lines.append)


def test_session_steps_pauses_and_changes_speed(run):
    lines = []
    s = _session(run, lines)
    dt = s.env.sim.control_dt
    p0 = s.env.sim.qpos[0, :3].copy()
    assert s.due(10 * dt + 1e-9) == 10  # real time: one control step per control period
    s.advance(10)
    assert not np.allclose(s.env.sim.qpos[0, :3], p0) and s.t == pytest.approx(10 * dt)
    s.key(KEYS_FASTER[0])
    assert s.speed == 2.0 and s.due(10 * dt + 1e-9) == 20
    s.key(KEYS_SLOWER[0])
    s.key(KEYS_SLOWER[0])
    assert s.speed == 0.5 and s.due(10 * dt + 1e-9) == 5
    s.key(KEY_SPACE)
    assert s.paused and s.due(1.0) == 0
    s.key(KEY_SPACE)
    assert s.due(100.0) == 50  # a stalled window never makes the drone jump
    s.key(KEY_BACKSPACE)
    assert s.t == 0.0 and not s.episodes


def test_finished_episodes_are_reported_and_the_next_one_starts(run):
    lines = []
    s = _session(run, lines)
    steps = s.env.max_steps + 2
    s.advance(steps)
    assert len(s.episodes) >= 1 and len(lines) == len(s.episodes)
    ep = s.episodes[0]
    assert ep["episode"] == 1
    assert ep["success"] or ep["crash"] in ("time limit", "ground", "gate", "out_of_box")
    assert "episode 1:" in lines[0] and "gates in" in lines[0]
    assert s.t < steps * s.env.sim.control_dt  # the clock restarted with the new episode


def test_model_based_controller_flies_live(tmp_path):
    from acmpc.baselines.reference import Reference
    from quadrace.drone import load_drone
    from quadrace.track import load_track

    ref = Reference.hover(load_track("hover"), load_drone("4s"), duration=2.0).save(tmp_path / "h.npz")
    setup = controller_setup("mpc", reference=str(ref))
    s = LiveSession(setup.env(1, 0), setup.controller, echo=lambda _: None)
    s.advance(20)
    assert np.isfinite(s.env.sim.qpos).all() and s.controller.failures == 0


def test_shipped_policy_flies_live():
    from hil.policy_rollout import exported_setup
    from hil.shipped import shipped

    if not shipped():
        pytest.skip("no policy in assets/policies/")
    setup = exported_setup(sorted(shipped())[0])
    s = LiveSession(setup.env(1, 0), setup.controller, echo=lambda _: None)
    s.advance(50)  # 1 s of the race, live-viewer stepping
    assert np.isfinite(s.env.sim.qpos).all() and s.controller.failures == 0 and s.env.gate_idx[0] >= 1


def test_view_without_a_display_says_what_to_do(run, monkeypatch):
    from cli import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = CliRunner().invoke(main, ["view", "--policy", str(run)])
    assert res.exit_code == 2 and "no display" in res.output and "quadrace replay" in res.output
    res = CliRunner().invoke(main, ["view", "--reference", "x.npz"])
    assert res.exit_code == 2 and "--controller mpc" in res.output
