"""The wheel carries what the package needs at run time: the assets and the built MPC core (no compiler after
install)."""

import glob
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_has_assets_and_the_built_core_and_runs_from_its_own_files_without_a_compiler(tmp_path):
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(ROOT),
                          "-w", str(tmp_path / "wh")], capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "No module named" in res.stderr:
        pytest.skip(f"no build backend in this environment: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stderr
    wheel = glob.glob(str(tmp_path / "wh" / "*.whl"))[0]
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("acmpc/_diffmpc") and n.endswith(".so") for n in names), names
    assert not any(n.endswith(".cpp") for n in names)  # the source is for building (sdist), not for running
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta.splitlines(), meta[:800]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names
    for need in ("quadrace/assets/drones/4s.xml", "quadrace/assets/drones/4s.yaml",
                 "quadrace/assets/tracks/circle.yaml", "quadrace/assets/randomization/transfer.yaml", "cli.py",
                 "acmpc/baselines/planner.py", "acmpc/controllers.py", "commands/train.py", "commands/flight.py",
                 "commands/world.py", "acmpc/configs/circle_quick.yaml",
                 "acmpc/configs/ablation/f_new_default.yaml"):
        assert need in names, need
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import quadrace; from quadrace.track import load_track; from acmpc import _native; "
            f"assert str(quadrace.ASSETS_DIR).startswith({str(site)!r}); "
            "assert load_track('circle').num_gates == 8; "
            f"assert _native.core.__file__.startswith({str(site)!r}) and not _native.SRC.exists(); "
            "assert _native.model_sizes('rotor') == (13, 4); "
            "from acmpc.config import CONFIGS_DIR, TrainConfig; "
            f"assert str(CONFIGS_DIR).startswith({str(site)!r}); "
            "assert TrainConfig.from_yaml('circle_quick').track == 'circle'; print('ok')")
    # no compiler reachable: CXX points nowhere and PATH holds only the interpreter's folder
    env = dict(os.environ, PYTHONPATH=str(site), CXX=str(tmp_path / "no-compiler"),
               PATH=str(Path(sys.executable).parent))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
    # the command line from the wheel's own files: every command module is packaged
    cli = subprocess.run([sys.executable, "-c", "import cli; cli.main(['bench', '--help'])"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and "mpc-accuracy" in cli.stdout, cli.stderr


def test_every_declared_dependency_is_imported_by_the_package():
    """pyproject's run-time dependencies each appear as an import in quadrace/, acmpc/, hil/, commands/ or cli.py (a
    declared package nothing imports is dead weight for every user; docs/dependencies.md says where each is used)."""
    import re
    import tomllib

    root = Path(__file__).resolve().parents[1]
    deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    import_name = {"dm-env": "dm_env", "pyyaml": "yaml", "tensorboard": "torch.utils.tensorboard"}
    source = "\n".join(p.read_text() for folder in ("quadrace", "acmpc", "hil", "commands")
                       for p in (root / folder).rglob("*.py")) + (root / "cli.py").read_text()
    for dep in deps:
        name = re.split(r"[<>=!~ \[;]", dep, maxsplit=1)[0].strip().lower()
        mod = import_name.get(name, name.replace("-", "_"))
        assert re.search(rf"^\s*(import|from) {re.escape(mod)}\b", source, re.M), f"{name}: declared, never imported"


def test_the_license_is_stated_in_one_voice_by_the_file_the_metadata_the_card_writer_and_every_shipped_card():
    import json
    import tomllib

    from hil.policy_card import LICENSE

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == LICENSE == "MIT" and project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Permission is hereby granted, free of charge" in text
    cards = sorted((ROOT / "assets" / "policies").glob("*.json"))
    assert cards and all(json.loads(p.read_text()).get("license") == LICENSE for p in cards), cards
