"""One controller contract from eval to fly: the object ``eval`` scores, flown through the flight runtime's
``PolicyRunner`` on the states it saw, gives the same actions bit for bit (``fly --policy NAME`` and
``eval --policy NAME`` fly the same class)."""

import numpy as np
import pytest

from acmpc.evaluate import fly_episodes
from hil.policy_runner import PolicyRunner
from hil.state import VehicleState
from quadrace.drone import load_drone
from quadrace.env import EnvConfig, QuadRaceVectorEnv
from quadrace.track import load_track


class Recorder:
    """The controller itself, its (states, action) sequence kept."""

    def __init__(self, ctl):
        self.ctl, self.states, self.actions = ctl, [], []

    def __getattr__(self, name):
        return getattr(self.ctl, name)

    def reset(self, world, num):
        self.ctl.reset(world, num)

    def act(self, states, active=None):
        a = self.ctl.act(states, active)
        self.states.append(states)
        self.actions.append(a.copy())
        return a


def _fly_then_replay_in_flight(ctl, env, drone, track):
    """Fly ``ctl`` one episode in ``fly_episodes``, then feed its recorded states to the same object through
    ``PolicyRunner``: (eval actions (T, 4), flight actions (T, 4), eval stages (T,), flight stages (T,))."""
    rec = Recorder(ctl)
    batch = fly_episodes(env, rec, seed=5)
    assert batch.steps == len(rec.states) > 10
    runner = PolicyRunner(ctl, drone, track)  # resets the same object for one vehicle
    assert runner.controller is ctl
    flown, gates = [], []
    for s in rec.states:
        x = s.x[0]
        flown.append(runner.act(VehicleState(t=float(s.t[0]), p=x[:3], q=x[3:7], v=x[7:10], omega=x[10:13])))
        gates.append(runner.gate_idx)  # advanced on this state: the stage act fed the controller
    return (np.concatenate(rec.actions), np.array(flown), np.concatenate([s.stage for s in rec.states]),
            np.array(gates))


@pytest.mark.parametrize("name", ["circle_acmpc_transfer", "circle_acmlp_estimate"])
def test_fly_flies_the_export_eval_scored_with_the_same_actions(name):
    from hil.policy_rollout import exported_setup
    from hil.shipped import shipped

    if name not in shipped():
        pytest.skip(f"{name} is not shipped")
    setup = exported_setup(name, env_overrides={"time_limit": 2.0})
    ctl = setup.controller
    assert type(PolicyRunner(name, load_drone(setup.drone), load_track(setup.track)).controller) is type(ctl)
    env = setup.env(1, 5)
    evald, flown, stage, gates = _fly_then_replay_in_flight(ctl, env, env.drone, env.track)
    assert np.array_equal(evald, flown)
    assert np.array_equal(stage, gates) and stage[-1] >= 1  # the flight's gate counter is the env's: gates passed
    assert ctl.failures == 0 and np.all(np.isfinite(flown))


@pytest.mark.parametrize("name", ["mpc", "l1mpc"])
def test_fly_flies_the_tracking_controller_eval_scored_with_the_same_actions(name, tmp_path):
    from acmpc.baselines.reference import Reference
    from acmpc.controller_registry import build_controller

    drone, track = load_drone("4s"), load_track("hover")
    ref = Reference.hover(track, drone, duration=2.0)
    ctl, _ = build_controller(name, reference=ref)
    env = QuadRaceVectorEnv(track, 1, "nominal", drone, EnvConfig(start_cube=0.6, time_limit=1.0), seed=5)
    evald, flown, _, _ = _fly_then_replay_in_flight(ctl, env, drone, track)
    assert np.array_equal(evald, flown) and np.all(np.isfinite(flown))
