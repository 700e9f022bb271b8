"""The examples run: ``examples/sb3_ppo_hover.py`` with a tiny step count trains, saves and evaluates."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sb3_ppo_hover_trains_saves_and_is_scored_by_quadrace_eval(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "run"
    s = _load("sb3_ppo_hover").main(["--steps", "128", "--drones", "8", "--n-steps", "16", "--batch-size", "64",
                                     "--episodes", "4", "--out", str(out), "--quiet"])
    assert (out / "model.zip").is_file() and (out / "vecnormalize.pkl").is_file()
    assert s["episodes"] == 4 and s["controller"] == "sb3" and s["task"] == "hover"
    assert s["sb3_normalize"] == str(out / "vecnormalize.pkl")
    assert json.loads((out / "eval_sb3.json").read_text())["episodes"] == 4
    assert "success rate" in capsys.readouterr().out
