"""Parallel seed jobs (``train_seeds(..., jobs=2)``, also behind every learning-curve study): a kill stops them, a
finished job exits clean."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = """
import sys
from acmpc.config import TrainConfig
from acmpc.seeds import train_seeds
cfg = TrainConfig(track="hover", agent="acmlp", drones=4, n_steps=10, minibatch_size=20, epochs=1,
                  iterations=100000, hidden=[8], checkpoint_every=1, eval_episodes=0)
train_seeds(cfg, [0, 1], sys.argv[1], jobs=2, progress=False)
"""


def test_sigterm_on_a_parallel_seed_job_stops_its_workers(tmp_path):
    """SIGTERM on the parent ends it with an error and ends both trainings (they used to go on as orphans)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics = [tmp_path / f"s{s}" / "metrics.jsonl" for s in (0, 1)]
    deadline = time.monotonic() + 120
    try:
        while not all(m.exists() and m.stat().st_size > 0 for m in metrics):
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the two trainings did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) != 0
    finally:
        if proc.poll() is None:
            proc.kill()
    sizes = [m.stat().st_size for m in metrics]
    time.sleep(2.0)  # an iteration here takes a few ms: a surviving worker would have logged many rows
    assert [m.stat().st_size for m in metrics] == sizes


def test_a_finished_parallel_seed_job_exits_clean(tmp_path):
    """Both runs finish and the process ends with nothing on stderr (the pool's workers used to be terminated on
    the way out, leaving "resource_tracker: ... leaked semaphore objects" behind)."""
    script = SCRIPT.replace("iterations=100000", "iterations=1").replace("eval_episodes=0", "eval_episodes=2")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert all((tmp_path / f"s{s}" / "checkpoint.pt").exists() for s in (0, 1))
    assert "leaked" not in res.stderr, res.stderr[-2000:]
