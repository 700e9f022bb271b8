"""Named reward terms: the default weights give exactly the recorded rewards (step and MPVE predictions), the terms
sum to the reward, a weight changes its own term only, bad weights are refused, and the env reports the terms."""

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from quadrace import ConfigError
from quadrace.env import EnvConfig, QuadRaceEnv, QuadRaceVectorEnv
from quadrace.rotations import quat_to_matrix
from quadrace.tasks import HoverReward, HoverTask, RacingReward, RacingTask, racing
from quadrace.track import load_track

# Inputs (a batch of 64 drones on the circle / hover tracks: gate passages, finishes, crashes, curriculum starts)
# and the rewards the tasks gave them before the reward became a table of terms (the weights were constants then).
REFERENCE = json.loads((Path(__file__).parent / "data" / "reward_reference.json").read_text())


def _inputs():
    x = {k: np.array(v) for k, v in REFERENCE["inputs"].items()}
    x["crashed"] = x["crashed"].astype(bool)
    T = x["wseq"].shape[0]
    x["Rseq"] = np.broadcast_to(x["R"], (T + 1, *x["R"].shape))
    x["vseq"] = np.broadcast_to(x["v"], (T + 1, *x["v"].shape))
    x["wfull"] = np.concatenate([x["w"][None], x["wseq"]], axis=0)  # rates at steps 0..T
    return x


def _exactly(got, key):
    want = np.array(REFERENCE["rewards"][key])
    assert got.shape == want.shape and got.tobytes() == want.astype(got.dtype).tobytes(), key


def test_default_weights_give_the_recorded_rewards_bit_for_bit():
    x = _inputs()
    rt = RacingTask(load_track("circle"))
    res = rt.step(x["stage"], x["start_stage"], x["p_prev"], x["p"], x["R"], x["v"], x["w"], x["crashed"])
    _exactly(res.reward, "racing_reward")
    _exactly(res.stage, "racing_stage")
    _exactly(res.finished, "racing_finished")
    assert res.finished.sum() >= 3 and (res.stage > x["stage"]).sum() >= 10 and x["crashed"].sum() >= 5
    _exactly(racing.trajectory_rewards(rt.track, x["stage"], x["pseq"], x["wseq"]), "racing_traj")
    _exactly(rt.predicted(x["stage"], x["pseq"], x["Rseq"], x["vseq"], x["wfull"])[1], "racing_pred")  # MPVE's
    ht = HoverTask(load_track("hover"))
    zero = np.zeros(64, dtype=np.int64)
    hres = ht.step(zero, zero, x["hover_p"], x["hover_p"], x["R"], x["v"], x["w"], x["crashed"])
    _exactly(hres.reward, "hover_reward")
    _exactly(ht.predicted(zero, x["hover_pseq"], x["Rseq"], x["vseq"], x["wfull"])[1], "hover_pred")


@pytest.mark.parametrize("task_cls,track", [(RacingTask, "circle"), (HoverTask, "hover")])
def test_terms_sum_to_the_reward_and_a_crash_replaces_them(task_cls, track):
    x = _inputs()
    task = task_cls(load_track(track))
    p_prev = x["p_prev"] if track == "circle" else x["hover_p"]
    p = x["p"] if track == "circle" else x["hover_p"]
    res = task.step(x["stage"] if track == "circle" else np.zeros(64, dtype=np.int64), x["start_stage"], p_prev, p,
                    x["R"], x["v"], x["w"], x["crashed"])
    assert tuple(res.terms) == task.reward_terms and task.reward_terms[-1] == "crash"
    np.testing.assert_array_equal(functools.reduce(np.add, res.terms.values()), res.reward)
    crashed = x["crashed"]
    assert np.all(res.terms["crash"][crashed] == task.crash_reward) and np.all(res.terms["crash"][~crashed] == 0)
    for name in task.reward_terms[:-1]:
        assert np.all(res.terms[name][crashed] == 0.0), name


def test_a_weight_scales_its_own_term_only():
    x = _inputs()
    track = load_track("circle")
    args = (x["stage"], x["start_stage"], x["p_prev"], x["p"], x["R"], x["v"], x["w"], x["crashed"])
    base = RacingTask(track).step(*args)
    half = RacingTask(track, {"gate": 5.0, "crash": -3}).step(*args)
    assert RacingTask(track, {"gate": 5.0}).weights == RacingReward(gate=5.0)
    np.testing.assert_array_equal(half.terms["gate"], 0.5 * base.terms["gate"])
    np.testing.assert_array_equal(half.terms["crash"], 0.3 * base.terms["crash"])
    for name in ("progress", "rate", "finish"):
        np.testing.assert_array_equal(half.terms[name], base.terms[name])
    np.testing.assert_array_equal(half.stage, base.stage)
    assert np.any(half.terms["gate"] > 0)


def test_clearance_term_penalizes_a_pass_near_the_frame_only():
    """A pass 0.30 m from the edge of the opening costs
    w x (0.5 - 0.3); a centre pass and a miss cost nothing; the terms still sum to the reward, and the MPVE
    prediction (trajectory_rewards) carries the same term."""
    track = load_track("circle")
    R = track.gate_rot[0]  # columns: pass direction, gate y, gate z
    g = track.gate_pos[0]
    half = 0.5 * track.gate_size[0]
    offsets = np.array([0.0, half - 0.30, half + 0.2])  # centre,, 0.30 m clearance, outside the opening
    p_prev = g - R[:, 0] * 0.2 + offsets[:, None] * R[:, 1]
    p = g + R[:, 0] * 0.2 + offsets[:, None] * R[:, 1]
    stage = np.zeros(3, dtype=np.int64)
    w = np.zeros((3, 3))
    task = RacingTask(track, {"clearance": -20.0, "clearance_margin": 0.5})
    res = task.step(stage, stage, p_prev, p, np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3)), w,
                    np.zeros(3, dtype=bool))
    np.testing.assert_allclose(res.terms["clearance"], [0.0, -20.0 * 0.2, 0.0], atol=1e-9)
    np.testing.assert_allclose(functools.reduce(np.add, res.terms.values()), res.reward)
    base = RacingTask(track).step(stage, stage, p_prev, p, np.broadcast_to(np.eye(3), (3, 3, 3)), np.zeros((3, 3)),
                                  w, np.zeros(3, dtype=bool))
    np.testing.assert_allclose(res.reward - base.reward, [0.0, -4.0, 0.0], atol=1e-9)
    traj = racing.trajectory_rewards(track, stage, np.stack([p_prev, p]), w[None], task.weights)
    np.testing.assert_allclose(traj[0], res.reward, atol=1e-9)
    with pytest.raises(ConfigError, match="clearance_margin"):
        RacingTask(track, {"clearance_margin": -0.1})


@pytest.mark.parametrize("weights,needle", [
    ({"gates": 5.0}, "unknown weight 'gates' for the racing task "
                     "(known: progress, rate, gate, clearance, clearance_margin, finish, crash)"),
    ({"gate": float("nan")}, "reward weight 'gate' (RacingReward) must be a finite number"),
    ({"rate": "0.01"}, "reward weight 'rate' (RacingReward) must be a finite number"),
    ({"finish": True}, "reward weight 'finish' (RacingReward) must be a finite number"),
    ([("gate", 5.0)], "reward_weights of the racing task must be a mapping"),
    (HoverReward(), "reward_weights of the racing task must be a mapping"),
])
def test_bad_weights_are_refused_by_name(weights, needle):
    with pytest.raises(ConfigError) as exc:
        QuadRaceVectorEnv("circle", 1, config=EnvConfig(reward_weights=weights))
    assert needle in str(exc.value)


def test_hover_cost_weights_must_not_be_negative():
    with pytest.raises(ConfigError, match="reward weight 'vel' \\(HoverReward\\) must be >= 0"):
        QuadRaceVectorEnv("hover", 1, config=EnvConfig(reward_weights={"vel": -0.1}))
    assert QuadRaceVectorEnv("hover", 1, config=EnvConfig(reward_weights={"crash": -1})).task.crash_reward == -1.0


@pytest.mark.parametrize("track", ["circle", "hover"])
@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_env_info_has_each_terms_batch_mean(track, mode):
    """info["reward_terms"] sums to the batch's mean reward, with the action_rate term; NEXT_STEP's reset steps
    score nothing, their terms neither."""
    cfg = EnvConfig(gate_start_prob=0.7, action_rate_penalty=0.3, reward_weights={"crash": -7.0})
    env = QuadRaceVectorEnv(track, 8, "nominal", config=cfg, seed=5, autoreset_mode=mode)
    env.reset(seed=5)
    rng = np.random.default_rng(1)
    seen = dict.fromkeys(env.task.reward_terms, 0.0)
    for _ in range(80):
        _, r, *_, info = env.step(env.hover_action + rng.normal(0, 1, (8, 4)) * [3.0, 1.5, 1.5, 0.5])
        terms = info["reward_terms"]
        assert list(terms) == [*env.task.reward_terms, "action_rate"]
        assert sum(terms.values()) == pytest.approx(r.mean(), abs=1e-12)
        assert terms["action_rate"] < 0
        for k in seen:
            seen[k] = min(seen[k], terms[k])
    assert seen["crash"] <= -7.0 / 8  # some drone crashed, with the configured crash reward
    off = QuadRaceVectorEnv(track, 2, "nominal", seed=0)
    off.reset(seed=0)
    assert off.step(np.tile(off.hover_action, (2, 1)))[-1]["reward_terms"]["action_rate"] == 0.0


def test_single_env_reports_its_drones_terms():
    env = QuadRaceEnv("circle")
    env.reset(seed=0)
    _, r, *_, info = env.step(env.venv.hover_action)
    assert sum(info["reward_terms"].values()) == pytest.approx(r, abs=1e-12)


def test_mpve_predictions_follow_the_weights():
    """With other weights, the task's rewards along a recorded trajectory (MPVE's) still equal the stepped ones."""
    env = QuadRaceVectorEnv("circle", 4, "nominal", seed=1,
                            config=EnvConfig(reward_weights={"progress": 2.0, "rate": -0.5, "gate": 3.0}))
    env.reset(seed=1)
    stage0, rec, rews = env.gate_idx.copy(), [], []

    def record():
        s = env.sim
        rec.append((s.qpos[:, :3].copy(), quat_to_matrix(s.qpos[:, 3:7]), s.qvel[:, :3].copy(), s.qvel[:, 3:6].copy()))

    record()
    for _ in range(5):
        _, r, term, trunc, _ = env.step(np.tile(env.hover_action + [2.0, 0.3, 0.0, 0.0], (4, 1)))
        assert not (term | trunc).any()
        rews.append(r)
        record()
    p, R, v, w = (np.array(z) for z in zip(*rec, strict=True))
    _, r_pred = env.task.predicted(stage0, p, R, v, w)
    np.testing.assert_allclose(r_pred, np.array(rews), rtol=1e-10, atol=1e-12)
    default = RacingTask(env.track).predicted(stage0, p, R, v, w)[1]
    assert not np.allclose(r_pred, default)


@pytest.mark.parametrize("track", ["hover", "circle"])
def test_trainer_logs_each_terms_mean_to_metrics_and_tensorboard(tmp_path, track):
    """Two tiny iterations (no episode reaches its time limit, so no bootstrap is added to the rewards): the
    reward_<term> of a row sum to its reward_mean, in metrics.jsonl and TensorBoard."""
    from tiny_configs import tiny_cfg

    from acmpc.ppo import Trainer
    from acmpc.train_log import tb_tag

    tr = Trainer(tiny_cfg(track=track, iterations=2, action_rate_penalty=0.05), tmp_path / "r", quiet=True)
    tr.train(progress=False)
    names = [f"reward_{k}" for k in (*tr.env.task.reward_terms, "action_rate")]
    rows = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    tb = _tb_scalars(tmp_path / "r" / "tb")
    assert ("reward/progress" in tb) == (track == "circle") and "reward/mean" in tb
    for i, row in enumerate(rows):
        # reward_mean is the float32 buffer's mean
        assert sum(row[k] for k in names) == pytest.approx(row["reward_mean"], rel=1e-6, abs=1e-9)
        assert row["reward_action_rate"] < 0
        for k in names:  # reward/<term>
            assert tb[tb_tag(k)][i] == pytest.approx(row[k], rel=1e-6, abs=1e-9), k  # float32 there
    assert len(rows) == 2


def _tb_scalars(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
