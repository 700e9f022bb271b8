"""dm_env adapter: dm_env's own conformance mixin, plus the termination / truncation discounts."""

import unittest

import numpy as np
import pytest
from dm_env import test_utils

from quadrace.dm_env_adapter import QuadRaceDmEnv
from quadrace.env import EnvConfig


class QuadRaceDmEnvConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        return QuadRaceDmEnv(track="circle", seed=0, config=EnvConfig(time_limit=0.5))

    def make_action_sequence(self):
        rng = np.random.default_rng(0)
        spec = self.environment.action_spec()
        for _ in range(60):
            yield rng.uniform(spec.minimum, spec.maximum).astype(spec.dtype)


@pytest.mark.parametrize("action_space", [None, "normalized", "physical"])
def test_the_action_spec_is_float32_with_the_wrapped_gymnasium_action_spaces_bounds(action_space):
    kw = {} if action_space is None else {"action_space": action_space}
    env = QuadRaceDmEnv(track="hover", seed=0, **kw)
    spec, space = env.action_spec(), env.gym_env.action_space
    assert spec.dtype == space.dtype == np.float32 and spec.shape == space.shape == (4,)
    np.testing.assert_array_equal(spec.minimum, space.low)
    np.testing.assert_array_equal(spec.maximum, space.high)
    if action_space == "physical":
        np.testing.assert_array_equal(spec.maximum, env.gym_env.venv.action_high.astype(np.float32))
    else:  # the default, as the gymnasium ids: [-1, 1], 0 = hover
        np.testing.assert_array_equal(spec.minimum, -np.ones(4, np.float32))
        np.testing.assert_array_equal(spec.maximum, np.ones(4, np.float32))
        env.reset()
        env.step(np.zeros(4, np.float32))
        np.testing.assert_array_equal(env.gym_env.venv.prev_action[0], env.gym_env.venv.hover_action)


def test_crash_terminates_with_zero_discount_and_timeout_truncates_with_one():
    env = QuadRaceDmEnv(track="hover", seed=1, config=EnvConfig(time_limit=0.2), action_space="physical")
    env.reset()
    ts = env.step(np.array([9.81, 0.0, 0.0, 0.0]))
    while not ts.last():
        ts = env.step(np.array([9.81, 0.0, 0.0, 0.0]))
    assert ts.discount == 1.0  # hovering until the 0.2 s limit: truncated
    assert env.step(np.zeros(4)).first()  # the step after LAST starts a new episode
    env = QuadRaceDmEnv(track="circle", seed=1)  # normalized: -1 thrust = none
    env.reset()
    no_thrust = np.array([-1.0, 0.0, 0.0, 0.0], np.float32)
    ts = env.step(no_thrust)  # falls to the ground
    while not ts.last():
        ts = env.step(no_thrust)
    assert ts.discount == 0.0 and ts.reward < 0
