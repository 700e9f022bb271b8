"""Data-parallel PPO (acmpc.distributed): exact equivalence with one process, normalizer merge, torchrun runs
that checkpoint and resume on 1 and 2 ranks, and a dead rank ending the job."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

from acmpc.config import TrainConfig
from acmpc.distributed import DistContext, combine_moments, gloo_threads, join_group, shutdown
from acmpc.ppo import Trainer
from acmpc.rollout_buffer import Rollout

CFG = dict(track="hover", agent="acmpc", drones=8, n_steps=6, minibatch_size=24, epochs=2, hidden=[16, 16], seed=5,
           eval_episodes=0, threads=1)
WORLD = 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_slice(buf: dict, r: int, bl: int) -> Rollout:
    """Rank r's drones of a global (T, B, ...) buffer (u_init is (T, N, B, nu))."""
    out = {}
    for k, v in buf.items():
        if v is None:
            out[k] = None
        elif k == "u_init":
            out[k] = v[:, :, r * bl:(r + 1) * bl].copy()
        else:
            out[k] = v[:, r * bl:(r + 1) * bl].copy()
    return Rollout(**out)


def _schedules(T: int, bl: int, epochs: int, mb_local: int, seed: int):
    """Per-rank local minibatch indices and the one global schedule that is their union."""
    g = torch.Generator().manual_seed(seed)
    n_l, B = T * bl, bl * WORLD
    local = [[[] for _ in range(epochs)] for _ in range(WORLD)]
    glob = [[] for _ in range(epochs)]
    for e in range(epochs):
        perms = [torch.randperm(n_l, generator=g) for _ in range(WORLD)]
        for k in range(n_l // mb_local):
            parts = []
            for r in range(WORLD):
                idx = perms[r][k * mb_local:(k + 1) * mb_local]
                local[r][e].append(idx)
                t, b = idx // bl, idx % bl
                parts.append(t * B + r * bl + b)  # the same samples in the global (T, B) flattening
            glob[e].append(torch.cat(parts))
    return local, glob


def _epochs_run(extra: dict | None) -> float:
    """The update's length for the test's settings: every epoch without a target, else one epoch, or one step of
    the two minibatches per epoch when the KL is checked per minibatch."""
    if not extra:
        return CFG["epochs"]
    return 0.5 if extra.get("kl_stop") == "minibatch" else 1


def _rank_update(rank: int, port: int, tmp: str, buf: dict, last_value: np.ndarray, schedules,
                 extra: dict | None = None) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    join_group(rank, WORLD)
    ctx = DistContext(rank, WORLD)
    tr = Trainer(TrainConfig(**CFG, **(extra or {})), f"{tmp}/ranks", quiet=True, ctx=ctx)
    bl = tr.drones
    tr._last_value = last_value[rank * bl:(rank + 1) * bl]
    res = tr.update(_rank_slice(buf, rank, bl), schedule=schedules[rank])
    assert res["epochs_run"] == _epochs_run(extra)
    if rank == 0:
        torch.save({k: v.clone() for k, v in tr.agent.state_dict().items()}, f"{tmp}/ranks.pt")
    # the product's way out (a failure above ends this process, and spawn ends its peer). Gloo's threads must be
    # gone before this rank exits right after its last collective: left running, they made about half of these
    # runs abort at interpreter exit (distributed.join_group)
    assert gloo_threads() > 0 or not os.path.isdir("/proc/self/task")
    assert shutdown(ctx) == 0 and gloo_threads() == 0


def _fields(buf: Rollout) -> dict:
    return {k: getattr(buf, k) for k in Rollout.__dataclass_fields__}


@pytest.mark.parametrize("extra", [None, {"target_kl": 1e-12}, {"target_kl": 1e-12, "kl_stop": "minibatch"}])
def test_two_ranks_take_the_same_step_as_one_process(tmp_path, extra):
    """One update: 2 ranks x 4 drones == 1 process x 8 drones on the same samples and minibatches (AC-MPC, so the
    gradients pass through the MPC); a different minibatch schedule moves the parameters measurably. With a
    target_kl that the first epoch exceeds, both ranks stop after it together (the KL is the global mean), as one
    process does; checked per minibatch, both stop after the first step."""
    ref = Trainer(TrainConfig(**CFG, **(extra or {})), tmp_path / "one", quiet=True)
    init = {k: v.clone() for k, v in ref.agent.state_dict().items()}
    buf = ref.rollout()[0]
    last_value = ref._last_value.copy()
    local, glob = _schedules(CFG["n_steps"], CFG["drones"] // WORLD, CFG["epochs"],
                             CFG["minibatch_size"] // WORLD, seed=0)
    assert ref.update(buf, schedule=glob)["epochs_run"] == _epochs_run(extra)
    one = ref.agent.state_dict()
    torch.multiprocessing.spawn(_rank_update, args=(_free_port(), str(tmp_path), _fields(buf), last_value, local,
                                                    extra), nprocs=WORLD, join=True)
    two = torch.load(tmp_path / "ranks.pt")
    diff = max(float((one[k] - two[k]).abs().max()) for k in one)
    moved = max(float((one[k] - init[k]).abs().max()) for k in one)
    print(f"2 ranks vs 1 process: max abs param diff {diff:.2e}, update moved them by {moved:.2e}")
    assert diff < 1e-6, diff
    assert moved > 1e-4  # the update did something, so agreeing is not trivial
    # sensitivity: another schedule over the same data gives other parameters
    other = Trainer(TrainConfig(**CFG, **(extra or {})), tmp_path / "other", quiet=True)
    other._last_value = last_value
    other.update(buf, schedule=_schedules(CFG["n_steps"], 4, CFG["epochs"], 12, seed=1)[1])
    assert max(float((other.agent.state_dict()[k] - one[k]).abs().max()) for k in one) > 1e3 * max(diff, 1e-9)


def test_merged_normalizer_moments_equal_one_pass():
    rng = np.random.default_rng(0)
    parts = [rng.normal(3.0, 2.0, size=(n, 5)) for n in (7, 13, 1)]
    mean, var, count = combine_moments([(p.mean(0), p.var(0), float(len(p))) for p in parts])
    allx = np.concatenate(parts)
    assert count == len(allx)
    np.testing.assert_allclose(mean, allx.mean(0), rtol=1e-12)
    np.testing.assert_allclose(var, allx.var(0), rtol=1e-12)


def test_context_shards_and_refuses_uneven_splits():
    from quadrace import ConfigError

    ctx = DistContext(rank=1, world=4)
    assert ctx.shard(100, "drones") == 25 and ctx.seed(7) == 1007 and not ctx.is_main
    with pytest.raises(ConfigError, match="drones = 10 does not split over 4 ranks"):
        ctx.shard(10, "drones")
    assert DistContext().seed(7) == 7 and not DistContext().active


def _torchrun(args: list[str], cwd, timeout=240):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           "-m", "quadrace", "train", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


TINY = ["--track", "hover", "--agent", "acmlp", "--drones", "8", "--n-steps", "10", "--minibatch", "40",
        "--epochs", "2", "--hidden", "16,16", "--eval-episodes", "0"]


def test_torchrun_two_ranks_checkpoint_and_resume_on_one_and_two(tmp_path):
    import json

    from acmpc.checkpoint import load_checkpoint

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = tmp_path / "run"
    res = _torchrun([*TINY, "--iterations", "2", "--out", str(run)], cwd=root)
    assert res.returncode == 0, res.stderr[-3000:]
    ck = load_checkpoint(run)
    assert ck["world_size"] == 2 and ck["samples"] == 2 * 8 * 10 and len(ck["other_ranks"]) == 1
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and rows[-1]["samples"] == 160
    # resume on 2 ranks (each its own drones), then on 1 (networks kept, fresh episodes)
    res = _torchrun(["--resume", str(run), "--iterations", "3"], cwd=root)
    assert res.returncode == 0, res.stderr[-3000:]
    assert load_checkpoint(run)["iteration"] == 3
    res = subprocess.run([sys.executable, "-m", "quadrace", "train", "--resume", str(run), "--iterations", "4"],
                         cwd=root, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    ck = load_checkpoint(run)
    assert ck["iteration"] == 4 and ck["samples"] == 4 * 80 and "world_size" not in ck
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]


def _dying_rank(rank: int, port: int, tmp: str) -> None:
    from acmpc.distributed import RankLost

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    join_group(rank, WORLD)
    cfg = TrainConfig(**(CFG | {"agent": "acmlp", "iterations": 3}))
    tr = Trainer(cfg, f"{tmp}/run", quiet=True, ctx=DistContext(rank, WORLD))
    if rank == 1:
        os._exit(3)  # a rank that dies without a word
    try:
        tr.train(progress=False)
    except RankLost as exc:
        with open(f"{tmp}/rank0.txt", "w") as f:
            f.write(str(exc))
        os._exit(0)
    os._exit(5)  # training went on without its peer: wrong


def test_a_dead_rank_ends_the_job_with_a_clear_message(tmp_path):
    ctx = torch.multiprocessing.start_processes(_dying_rank, args=(_free_port(), str(tmp_path)), nprocs=WORLD,
                                                join=False, start_method="spawn")
    for p in ctx.processes:
        p.join(timeout=120)
    codes = [p.exitcode for p in ctx.processes]
    assert codes == [0, 3], codes
    msg = (tmp_path / "rank0.txt").read_text()
    assert "rank 0" in msg and "lost" in msg and "No checkpoint was written yet" in msg


def test_launcher_refuses_bad_nproc():
    from acmpc.launch import check_nproc
    from quadrace import ConfigError

    with pytest.raises(ConfigError, match="must be >= 1"):
        check_nproc(0, cores=2)
    with pytest.raises(ConfigError, match="more than 4x"):
        check_nproc(9, cores=2)
    with pytest.warns(RuntimeWarning, match="ranks will share cores"):
        check_nproc(3, cores=2)


@pytest.mark.parametrize("cli_args", [["study", "table1", "--run", "acmpc:vertical=runs/x", "--episodes", "3"],
                                      ["train", "--config", "c.yaml", "--resume"]])
def test_torchrun_hands_the_ranks_their_arguments_untouched(cli_args):
    """torchrun's own parser must not read the ranks' arguments (--run was refused as an ambiguous --run-path)."""
    from torch.distributed.run import get_args_parser

    from acmpc.launch import torchrun_command

    cmd = torchrun_command(2, 0, cli_args, "/some/dir")
    assert cmd[1:3] == ["-m", "torch.distributed.run"]
    parsed = get_args_parser().parse_args(cmd[3:])
    assert parsed.module and parsed.training_script == "quadrace" and parsed.training_script_args == cli_args
    assert parsed.log_dir == "/some/dir"


def test_a_launch_leaves_no_torchrun_folders_behind(tmp_path, monkeypatch):
    """torchrun keeps attempt folders in a /tmp/torchelastic_* folder of its own that it never removes; launched
    here its folders go to one that is removed when it ends (the ranks run ``train --help``: 2 s)."""
    import tempfile

    from acmpc.launch import launch_ranks

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))  # the launcher's and the ranks' temporary folders
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    assert launch_ranks(2, 0, None, ["--help"]) == 0
    assert sorted(p.name for p in tmp.iterdir()) == []


def test_train_nproc_refuses_what_does_not_split_before_starting(tmp_path):
    from click.testing import CliRunner

    from cli import main

    r = CliRunner().invoke(main, ["train", "--track", "hover", "--drones", "9", "--nproc", "2",
                                  "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "drones = 9 does not split over --nproc 2" in r.output
    assert not (tmp_path / "x").exists()
    r = CliRunner().invoke(main, ["train", "--nproc", "2", "--seeds", "0,1"])
    assert r.exit_code == 2 and "--seeds" in r.output


def test_a_launcher_restart_resumes_from_the_last_checkpoint(tmp_path, monkeypatch):
    """torchrun --max-restarts: a restarted rank (TORCHELASTIC_RESTART_COUNT > 0) continues the run in --out
    instead of refusing the folder that holds its checkpoint; a first start still refuses it."""
    from quadrace import ConfigError

    cfg = TrainConfig(**(CFG | {"agent": "acmlp", "iterations": 3, "checkpoint_every": 1}))
    Trainer(cfg, tmp_path / "run", quiet=True).train(progress=False, stop_after=2)
    with pytest.raises(ConfigError, match="already holds a checkpoint"):
        Trainer(cfg, tmp_path / "run", quiet=True)
    monkeypatch.setenv("TORCHELASTIC_RESTART_COUNT", "1")
    tr = Trainer(cfg, tmp_path / "run", quiet=True)
    assert tr.iteration == 2
    tr.train(progress=False)
    assert tr.iteration == 3


def _rank_moments(rank: int, port: int, tmp: str) -> None:
    import torch.distributed as dist

    from acmpc.distributed import merged_moments

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    join_group(rank, WORLD)
    try:
        x = np.random.default_rng(rank).normal(rank, 1.0 + rank, size=(5 + 3 * rank, 4))
        mean, var, count = merged_moments(x, DistContext(rank, WORLD))
        np.save(f"{tmp}/m{rank}.npy", np.concatenate([mean, var, [count]]))
    finally:
        dist.destroy_process_group()


def test_ranks_merge_normalizer_batches_into_the_one_pass_statistics(tmp_path):
    torch.multiprocessing.spawn(_rank_moments, args=(_free_port(), str(tmp_path)), nprocs=WORLD, join=True)
    allx = np.concatenate([np.random.default_rng(r).normal(r, 1.0 + r, size=(5 + 3 * r, 4)) for r in range(WORLD)])
    want = np.concatenate([allx.mean(0), allx.var(0), [len(allx)]])
    for r in range(WORLD):  # every rank holds the same merged statistics
        np.testing.assert_allclose(np.load(tmp_path / f"m{r}.npy"), want, rtol=1e-12)


def test_eval_nproc_two_gives_the_one_process_summary(tmp_path):
    """`quadrace eval RUN --nproc 2`: the ranks fly alternate chunks, rank 0 gathers them in chunk order; the
    summary equals one process's except for timings (chunk k's seed does not depend on who flies it)."""
    import json

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-m", "quadrace", "train", *TINY, "--iterations", "1", "--out", str(run)],
                         cwd=root, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    common = [sys.executable, "-m", "quadrace", "eval", str(run), "--episodes", "7", "--chunk", "2", "--json"]
    one = subprocess.run([*common, "--controller", "acmlp"], cwd=root, env=env, capture_output=True, text=True,
                         timeout=240)
    two = subprocess.run([*common, "--nproc", "2"], cwd=root, env=env, capture_output=True, text=True, timeout=240)
    assert one.returncode == 0 and two.returncode == 0, (one.stderr[-2000:], two.stderr[-2000:])
    a, b = json.loads(one.stdout.strip().splitlines()[-1]), json.loads(two.stdout.strip().splitlines()[-1])
    assert b["ranks"] == 2 and a["ranks"] == 1 and a["episodes"] == b["episodes"] == 7
    timing = {"wall_s", "controller_ms_per_step", "ranks"}
    assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}


def test_study_table1_nproc_two_gives_the_one_process_table(tmp_path):
    """`quadrace study table1 --nproc 2` (the paper protocol, one gust direction): each cell's chunks split over
    two ranks, rank 0 records; the cells equal one process's except for timings (and the second study reads the
    first's cached references)."""
    import json
    import shutil

    pytest.importorskip("casadi")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    common = [sys.executable, "-m", "quadrace", "study", "table1", "--only", "mpc", "--episodes", "3", "--chunk", "1",
              "--start-cube", "0.5", "--gust-directions", "+x"]
    one = subprocess.run([*common, "--out", str(tmp_path / "one")], cwd=root, env=env, capture_output=True,
                         text=True, timeout=600)
    assert one.returncode == 0, one.stderr[-3000:]
    (tmp_path / "two").mkdir()
    for ref in (tmp_path / "one").glob("reference_*"):
        shutil.copy(ref, tmp_path / "two" / ref.name)
    two = subprocess.run([*common, "--out", str(tmp_path / "two"), "--nproc", "2"], cwd=root, env=env,
                         capture_output=True, text=True, timeout=600)
    assert two.returncode == 0, two.stderr[-3000:]
    a, b = (json.loads((tmp_path / d / "table1.json").read_text())["cells"] for d in ("one", "two"))
    assert set(a) == set(b) == {"mpc/horizontal", "mpc/vertical", "mpc/vertical_gust+x"}
    assert {c["aero_model"] for c in a.values()} == {"realistic"}
    timing = {"wall_s", "controller_ms_per_step", "source"}  # source: each study's own copy of the reference
    for k in a:
        assert {f: v for f, v in a[k].items() if f not in timing} == {f: v for f, v in b[k].items() if f not in timing}
    assert two.stdout.count("| setting | controller |") == 1  # one table, printed by rank 0 only
