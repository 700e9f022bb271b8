"""Registry conformance: every registered task builds, steps, stays finite, evaluates, and predicts rewards the
way it steps (MuJoCo Playground / dm_control suite style)."""

import numpy as np
import pytest

from acmpc.config import TrainConfig
from acmpc.evaluate import evaluate_agent, format_summary
from acmpc.normalizer import RunningMeanStd
from acmpc.ppo import make_agent
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.rotations import quat_to_matrix
from quadrace.tasks import TASKS, make_task
from quadrace.track import load_track

NAMES = sorted(TASKS)


@pytest.mark.parametrize("name", NAMES)
def test_task_declares_the_protocol(name):
    cls = TASKS[name]
    task = make_task(load_track(cls.default_track))
    assert task.name == name and isinstance(task, cls)
    for attr in ("obs_dim", "crash_reward", "shows_lap_time", "ends_by_time"):
        assert hasattr(cls, attr), attr
    assert task.start_centre().shape == (3,)


@pytest.mark.parametrize("name", NAMES)
def test_env_builds_steps_and_stays_finite(name):
    env = QuadRaceVectorEnv(TASKS[name].default_track, 8, "realistic", config=EnvConfig(gate_start_prob=0.5),
                            seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8, env.task.obs_dim) and np.isfinite(obs).all()
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(150):
        a = env.hover_action + rng.normal(0, 1, (8, 4)) * [3.0, 1.0, 1.0, 0.5]
        obs, r, term, trunc, info = env.step(a)
        assert np.isfinite(obs).all() and np.isfinite(r).all()
        ended += int((term | trunc).sum())
        if "episode_end" in info:
            assert np.all(info["gates_passed"][info["episode_end"]] >= 0)
    assert ended > 0  # the random drones crash or time out: termination works


@pytest.mark.parametrize("name", NAMES)
def test_predicted_rewards_equal_stepped_rewards(name):
    """The task's rewards on a recorded trajectory (as MPVE uses them) equal the env's step rewards."""
    env = QuadRaceVectorEnv(TASKS[name].default_track, 4, "nominal", seed=1)
    env.reset(seed=1)
    ps, Rs, vs, ws, rews = [], [], [], [], []
    stage0 = env.gate_idx.copy()

    def record():
        s = env.sim
        ps.append(s.qpos[:, :3].copy())
        Rs.append(quat_to_matrix(s.qpos[:, 3:7]))
        vs.append(s.qvel[:, :3].copy())
        ws.append(s.qvel[:, 3:6].copy())

    record()
    for _ in range(5):
        a = np.tile(env.hover_action + [2.0, 0.3, 0.0, 0.0], (4, 1))
        _, r, term, trunc, _ = env.step(a)
        assert not (term | trunc).any()
        rews.append(r)
        record()
    obs_pred, r_pred = env.task.predicted(stage0, np.array(ps), np.array(Rs), np.array(vs), np.array(ws))
    np.testing.assert_allclose(r_pred, np.array(rews), rtol=1e-10, atol=1e-12)
    assert obs_pred.shape == (6, 4, env.task.obs_dim)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("agent", ["acmlp", "acmpc"])
def test_untrained_agent_evaluates(name, agent):
    cfg = TrainConfig(track=TASKS[name].default_track, agent=agent, hidden=[16, 16])
    env = QuadRaceVectorEnv(cfg.track, 1, seed=0)
    ag = make_agent(cfg, env)
    norm = RunningMeanStd((env.obs_dim,))
    summary, traj, actions, _ = evaluate_agent(cfg, ag, norm, episodes=4, seed=3)
    assert summary["task"] == name and 0.0 <= summary["success_rate"] <= 1.0
    assert np.isfinite(actions[~np.isnan(actions)]).all()
    summary["run"] = "untrained"
    assert name in format_summary(summary) or summary["track"] in format_summary(summary)


def test_unknown_task_in_a_track_file_names_the_registry(tmp_path):
    from quadrace import ConfigError

    bad = tmp_path / "t.yaml"
    bad.write_text("name: t\ntask: slalom\nstart: {pos: [0, 0, 1]}\nworld_box: {min: [-5, -5, 0], max: [5, 5, 5]}\n")
    with pytest.raises(ConfigError, match="'task' must be one of 'racing', 'hover'.*slalom"):
        load_track(bad)
