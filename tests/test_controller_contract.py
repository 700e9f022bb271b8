"""The one controller contract (quadrace/controller.py): the states and world the eval harness builds from its env
are what flight builds from a vehicle estimate, and the task observation of those states is the env's own."""

import numpy as np
import pytest

from quadrace.controller import ControlStates, ControlWorld
from quadrace.drone import load_drone
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.track import load_track


@pytest.mark.parametrize("track, noise", [("circle", False), ("hover", False), ("circle", True)])
def test_the_observation_of_the_env_states_is_the_env_observation(track, noise):
    cfg = EnvConfig(pos_noise_range=(0.01, 0.02), att_noise_range=(0.01, 0.02)) if noise else EnvConfig()
    env = QuadRaceVectorEnv(track, 3, "nominal", "4s", cfg, seed=3)
    world = ControlWorld.of_env(env)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for k in range(40):
        s = ControlStates.of_env(env)
        assert np.array_equal(world.observation(s), obs)  # bit-identical: the same arithmetic
        np.testing.assert_array_equal(s.t, k * env.sim.control_dt * np.ones(3))
        a = env.hover_action + rng.normal(size=(3, 4)) * [1.0, 0.3, 0.3, 0.1]
        obs, *_ = env.step(a)
    assert world.obs_dim == env.obs_dim


def test_a_vehicle_world_and_one_vehicle_states_match_the_env():
    drone, track = load_drone("4s"), load_track("circle")
    env = QuadRaceVectorEnv(track, 1, "nominal", drone, seed=0)
    env.reset(seed=0)
    world, ours = ControlWorld.for_vehicle(drone, track, env.sim.control_dt), ControlWorld.of_env(env)
    for f in ("low", "high", "hover"):
        np.testing.assert_array_equal(getattr(world.action_map, f), getattr(ours.action_map, f))
    assert world.control_dt == ours.control_dt and world.task.name == ours.task.name
    x = env.mpc_state()[0]
    one = ControlStates.of_vehicle(x[:3], x[3:7], x[7:10], x[10:13], t=0.0, stage=int(env.gate_idx[0]))
    both = ControlStates.of_env(env)
    assert np.array_equal(one.x, both.x) and np.array_equal(one.stage, both.stage) and len(one) == 1
    assert np.array_equal(world.observation(one), ours.observation(both))
    assert np.array_equal(both.row(0).x, one.x)
    with pytest.raises(ValueError, match="states need"):
        ControlStates(np.zeros((2, 13)), np.zeros(1), np.zeros(2, np.int64))


def test_every_flight_and_eval_controller_declares_the_contract(tmp_path):
    from acmpc.baselines.reference import Reference
    from acmpc.controller_registry import build_controller
    from hil.policy_runner import flight_controller
    from hil.shipped import shipped
    from quadrace.controller import INPUTS, Controller

    drone, hover = load_drone("4s"), load_track("hover")
    ref = Reference.hover(hover, drone, duration=2.0).save(tmp_path / "h.npz")
    ctls = [build_controller("mpc", reference=str(ref))[0], build_controller("l1mpc", reference=str(ref))[0],
            flight_controller("builtin:gates", drone, load_track("circle")),
            flight_controller("builtin:hover", drone, hover)]
    ctls += [flight_controller(str(path), drone, load_track("circle")) for path in list(shipped().values())[:1]]
    for ctl in ctls:
        assert isinstance(ctl, Controller), ctl
        assert set(ctl.inputs) <= set(INPUTS) and ctl.inputs, ctl.name
        assert ctl.control_dt is None or ctl.control_dt > 0



class _Hover:
    """A minimal controller for the contract checks."""

    name, failures, control_dt, inputs = "hover", 0, None, ("t",)

    def reset(self, world, num):
        self.g = world.drone.gravity

    def act(self, states, active=None):
        return np.tile([self.g, 0.0, 0.0, 0.0], (len(states.t), 1))


class _UnknownInput(_Hover):
    inputs = ("t", "wind")


class _OtherPeriod(_Hover):
    control_dt = 0.01


class _NoInputs:
    name, failures, control_dt = "no_inputs", 0, None
    reset, act = _Hover.reset, _Hover.act


@pytest.mark.parametrize("cls, message", [
    (_UnknownInput, r"declares inputs \['wind'\] the states do not have"),
    (_OtherPeriod, "built for a 0.01 s control period; this world steps every 0.02 s"),
    (_NoInputs, "'no_inputs' lacks inputs of the controller contract"),
])
def test_the_eval_loop_refuses_a_controller_that_breaks_the_contract(cls, message):
    from acmpc.evaluate import fly_episodes
    from quadrace import ConfigError

    env = QuadRaceVectorEnv(load_track("hover"), 2, "nominal", load_drone("4s"), EnvConfig(time_limit=0.2), seed=0)
    with pytest.raises(ConfigError, match=message):
        fly_episodes(env, cls(), seed=0)
    assert fly_episodes(env, _Hover(), seed=0).steps > 1  # the same world flies a controller that keeps it


def test_eval_reports_the_return_discounted_from_each_start():
    """``result["discounted_return"]`` = sum_k EVAL_DISCOUNT^k r_k over each episode, recomputed here by stepping
    the same env from the same seed."""
    from acmpc.evaluate import EVAL_DISCOUNT, fly_episodes
    from quadrace.controller import ControlStates, ControlWorld

    def env():
        return QuadRaceVectorEnv(load_track("hover"), 3, "nominal", load_drone("4s"),
                                 EnvConfig(time_limit=0.3, start_cube=0.6), seed=0)

    batch = fly_episodes(env(), _Hover(), seed=4)
    e, ctl = env(), _Hover()
    e.reset(seed=4)
    ctl.reset(ControlWorld.of_env(e), 3)
    total, disc, active = np.zeros(3), 1.0, np.ones(3, bool)
    while active.any():
        _, r, term, trunc, _ = e.step(ctl.act(ControlStates.of_env(e)))
        total += np.where(active, disc * r, 0.0)
        disc *= EVAL_DISCOUNT
        active &= ~(term | trunc)
    np.testing.assert_allclose(batch.result["discounted_return"], total, rtol=1e-12)
    assert not np.allclose(batch.result["discounted_return"], batch.result["return"])  # it is discounted
