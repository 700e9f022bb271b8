"""Real PX4 SITL against our MuJoCo world (skipped unless QUADRACE_PX4_BUILD names a PX4 build folder).

    QUADRACE_PX4_BUILD=~/PX4-Autopilot/build/px4_sitl_default pytest tests/integration/test_px4_sitl.py -s

PX4 (airframe none_iris, parameters set by the flight for our 4s drone) connects to the world on TCP 4560 in
lockstep; the flight streams body rates over UDP 14540, arms, takes off to the track start, hovers, flies one lap
of the circle track with the built-in gate follower, lands. Takes ~60 s of wall time (real-time lockstep).

With ``QUADRACE_HOVER_RUN=runs/NAME`` (a trained AC-MPC or AC-MLP hover run) the run is exported and flown on the
hover track too: take off, 10 s of the policy holding (0, 0, 5), land (~45 s).
"""

import os
from pathlib import Path

import pytest

BUILD = os.environ.get("QUADRACE_PX4_BUILD")
HOVER_RUN = os.environ.get("QUADRACE_HOVER_RUN")
pytestmark = pytest.mark.skipif(not BUILD, reason="set QUADRACE_PX4_BUILD to a PX4 SITL build folder")


@pytest.mark.parametrize("state_source", ["px4", "mocap"])
def test_hover_and_one_lap_through_px4(tmp_path: Path, state_source: str):
    from hil.fly import FlyArgs, fly

    r = fly(FlyArgs(hil="px4-sitl", px4_build=BUILD, track="circle", out=str(tmp_path), yes=True,
                    state_source=state_source), echo=print)
    print(r)
    assert not r.crashed and r.trigger is None
    assert r.gates_passed == 8 == r.gates_total
    assert len(r.lap_times) == 1 and r.lap_times[0] < 30.0
    assert r.hover_thrust == pytest.approx(r.hover_thrust_theory, rel=0.05)
    assert r.landed
    assert r.bridge["actuator_msgs"] >= 0.99 * r.bridge["steps"]  # lockstep 1:1 after start-up
    # the flight runs on the simulation clock (hil.px4_bridge.LockstepClock): a busy machine slows it, never
    # speeds it up past PX4's real-time lockstep, and it must not stall
    assert 0.25 < r.bridge["rtf"] < 1.1
    assert (tmp_path / "flight.png").exists() and "ulog" in r.files


@pytest.mark.skipif(not HOVER_RUN, reason="set QUADRACE_HOVER_RUN to a trained hover run folder")
def test_exported_hover_policy_through_px4(tmp_path: Path):
    from hil.export import export_run
    from hil.fly import FlyArgs, fly

    policy = export_run(HOVER_RUN, tmp_path / "policy.qpol")
    r = fly(FlyArgs(hil="px4-sitl", px4_build=BUILD, track="hover", policy=str(policy), laps=2, out=str(tmp_path),
                    yes=True), echo=print)
    print(r)
    assert not r.crashed and r.trigger is None and r.landed
    assert r.mpc_failures == 0
    assert r.hold_error_m["second_half_max"] < 0.3
    assert r.policy_ms["p99"] < 20.0 and r.loop_period_ms["p99"] < 30.0


@pytest.mark.parametrize("policy,track", [("circle_acmpc_transfer", "circle"), ("splits_acmpc_transfer", "splits")])
def test_shipped_policy_flies_its_lap_with_the_default_command(tmp_path: Path, policy: str, track: str):
    """The README's command, limits from the card's envelope: the lap on mocap state, a safe landing."""
    from hil.fly import FlyArgs, fly

    r = fly(FlyArgs(hil="px4-sitl", px4_build=BUILD, policy=policy, track=track, state_source="mocap",
                    out=str(tmp_path), yes=True), echo=print)
    print(r)
    assert not r.crashed and r.trigger is None and r.landed
    assert r.gates_passed == r.gates_total and len(r.lap_times) == 1
    assert r.gate_clearance["min"] > 0.14  # the drone's half size: the true path cleared every frame
    assert r.px4_origin_world is not None and r.ulog_compare.get("position_diff_mean_m", 1.0) < 0.5


@pytest.mark.parametrize("ending", ["tilt@1.5", pytest.param("link@1.5", marks=pytest.mark.xfail(
    strict=True, reason="an offboard link cut at race speed is PX4's Land to fly: it stops in ~20 m but knows no "
                        "gates and touched down moving (docs/results.md#px4-sitl)"))])
def test_a_forced_ending_at_speed_stops_inside_the_braking_room_and_lands(tmp_path: Path, ending: str):
    from hil.fly import FlyArgs, fly
    from hil.fly_check import box_excursion
    from quadrace.track import load_track

    r = fly(FlyArgs(hil="px4-sitl", px4_build=BUILD, policy="circle_acmpc_transfer", track="circle",
                    state_source="mocap", out=str(tmp_path), yes=True, force_ending=ending), echo=print)
    print(r)
    assert r.trigger is not None and not r.crashed and r.landed
    import numpy as np

    track = load_track("circle")
    with np.load(tmp_path / "flight.npz") as z:
        assert box_excursion(z["truth_p"], track.box_min, track.box_max) < 20.0
