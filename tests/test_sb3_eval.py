"""``quadrace eval --sb3 model.zip``: a Stable-Baselines3 model scored by the one evaluation harness (same episodes,
starts and metrics as our own policies), a bad file a one-line error naming it, SB3 imported only when needed."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from acmpc.evaluate import ControllerSetup, evaluate_controller
from quadrace import ConfigError
from quadrace.controller import ControlStates, ControlWorld
from quadrace_cli.main import main

pytest.importorskip("stable_baselines3")


@pytest.fixture(scope="module")
def ppo_zip(tmp_path_factory):
    """A PPO model trained for one tiny update on the hover task (normalized actions, the adapter's default)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from quadrace.env import QuadRaceVectorEnv
    from quadrace.sb3_vec_env import QuadRaceSB3VecEnv

    folder = tmp_path_factory.mktemp("sb3")
    venv = QuadRaceSB3VecEnv(QuadRaceVectorEnv("hover", 4, seed=0))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16, 16]})
    model.set_logger(configure(str(folder / "log"), []))
    model.learn(total_timesteps=64)
    model.save(folder / "ppo_hover.zip")
    return folder / "ppo_hover.zip"


class HoverController:
    """The hover command for every drone: a reference controller through the same harness."""

    name, failures, control_dt, inputs = "hover", 0, None, ()

    def reset(self, world, num):
        self.hover = world.action_map.hover

    def act(self, states, active=None):
        return np.tile(self.hover, (len(states), 1))


def test_an_sb3_model_is_scored_like_our_own_controllers(ppo_zip):
    from stable_baselines3 import PPO

    from acmpc.sb3_policy import SB3Controller, evaluate_sb3, sb3_setup

    s = evaluate_sb3(ppo_zip, "hover", episodes=5, chunk=3, seed=7)
    assert s["episodes"] == 5 and s["controller"] == "sb3" and s["task"] == "hover" and s["seed"] == 7
    assert s["sb3_model"] == str(ppo_zip) and s["run"] == f"sb3 {ppo_zip}" and s["aero_model"] == "nominal"
    own = evaluate_controller("hover", episodes=5, chunk=3, seed=7,
                              setup=ControllerSetup(HoverController(), None, "hover", "nominal", "4s", {}))
    assert set(s) - {"sb3_model", "sb3_normalize"} == set(own)  # the same metrics, one harness
    # the same starts: chunk k's env is seeded seed + k for any controller
    setup = sb3_setup(ppo_zip, "hover")
    np.testing.assert_array_equal(setup.env(3, 7).reset(seed=7)[0], ControllerSetup(
        HoverController(), None, "hover", "nominal", "4s", {}).env(3, 7).reset(seed=7)[0])
    # its action is SB3's own deterministic prediction, mapped from [-1, 1] to physical units
    env = setup.env(3, 7)
    obs, _ = env.reset(seed=7)
    ctl = SB3Controller(ppo_zip)
    ctl.reset(ControlWorld.of_env(env), 3)
    a_n, _ = PPO.load(ppo_zip, device="cpu").predict(obs, deterministic=True)
    np.testing.assert_array_equal(ctl.act(ControlStates.of_env(env), np.ones(3, bool)),
                                  env.action_map.to_physical(a_n))


def test_quadrace_eval_takes_the_zip_by_option_and_by_suffix(ppo_zip):
    for args in (["eval", "--sb3", str(ppo_zip)], ["eval", str(ppo_zip)]):
        res = CliRunner().invoke(main, [*args, "--track", "hover", "--episodes", "3", "--json"])
        assert res.exit_code == 0, res.output
        s = json.loads(res.output.strip().splitlines()[-1])
        assert s["episodes"] == 3 and s["controller"] == "sb3" and "success_rate" in s and "return_mean" in s


def test_a_vecnormalize_file_normalizes_what_the_model_sees(ppo_zip, tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    from acmpc.sb3_policy import SB3Controller
    from quadrace.env import QuadRaceVectorEnv
    from quadrace.sb3_vec_env import QuadRaceSB3VecEnv

    vn = VecNormalize(QuadRaceSB3VecEnv(QuadRaceVectorEnv("hover", 2, seed=0)))
    vn.obs_rms.mean[:] = 1.0  # statistics that change what the policy sees
    vn.save(tmp_path / "vecnormalize.pkl")
    env = QuadRaceVectorEnv("hover", 2, seed=0)
    obs, _ = env.reset(seed=0)
    plain, normed = SB3Controller(ppo_zip), SB3Controller(ppo_zip, tmp_path / "vecnormalize.pkl")
    expect, _ = plain.policy.predict(vn.normalize_obs(obs).astype(np.float32), deterministic=True)
    normed.reset(ControlWorld.of_env(env), 2)
    np.testing.assert_array_equal(normed.act(ControlStates.of_env(env)), env.action_map.to_physical(expect))
    (tmp_path / "junk.pkl").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="junk.pkl: not a VecNormalize"):
        SB3Controller(ppo_zip, tmp_path / "junk.pkl")


def test_a_bad_zip_is_a_one_line_error_naming_the_file(ppo_zip, tmp_path):
    from acmpc.sb3_policy import load_sb3_policy

    bad = tmp_path / "broken.zip"
    bad.write_text("not a zip")
    with pytest.raises(ConfigError, match="broken.zip: not a Stable-Baselines3 model"):
        load_sb3_policy(bad)
    with pytest.raises(ConfigError, match="missing.zip: no such"):
        load_sb3_policy(tmp_path / "missing.zip")
    res = CliRunner().invoke(main, ["eval", str(bad), "--track", "hover", "--episodes", "2"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error: ") and str(bad) in line
    res = CliRunner().invoke(main, ["eval", "--sb3", str(ppo_zip), "--episodes", "2"])
    assert res.exit_code == 2 and "--track" in res.output  # a zip does not name its track
    res = CliRunner().invoke(main, ["eval", "--sb3", str(ppo_zip), "--track", "circle", "--episodes", "2"])
    assert res.exit_code == 2 and "observes" in res.output  # hover model, racing track: another observation


def test_without_stable_baselines3_the_error_names_the_extra(ppo_zip, monkeypatch):
    from acmpc.sb3_policy import load_sb3_policy
    from quadrace.extras import MissingExtra

    monkeypatch.setitem(sys.modules, "stable_baselines3.common.save_util", None)  # import -> ImportError
    with pytest.raises(MissingExtra, match=r"pip install 'quadrace\[sb3\]'"):
        load_sb3_policy(ppo_zip)
