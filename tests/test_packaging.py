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
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-v", "--no-deps", "--no-build-isolation", str(ROOT),
                          "-w", str(tmp_path / "wh")], capture_output=True, text=True, timeout=300)
    if res.returncode != 0 and "No module named" in res.stderr:
        pytest.skip(f"no build backend in this environment: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stderr
    # every data folder is packaged on purpose: setuptools warns of none it would ignore
    assert "would be ignored" not in res.stdout + res.stderr, res.stdout[-3000:]
    wheel = glob.glob(str(tmp_path / "wh" / "*.whl"))[0]
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("acmpc/_diffmpc") and n.endswith(".so") for n in names), names
    assert not any(n.endswith(".cpp") for n in names)  # the source is for building (sdist), not for running
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in meta.splitlines(), meta[:800]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names
    for need in ("quadrace/assets/drones/4s.xml", "quadrace/assets/drones/4s.yaml",
                 "quadrace/assets/tracks/circle.yaml", "quadrace/assets/randomization/transfer.yaml",
                 "acmpc/baselines/planner.py", "acmpc/controllers.py", "quadrace_cli/train.py",
                 "quadrace_cli/flight.py", "quadrace_cli/world.py", "quadrace_cli/main.py", "quadrace/__main__.py",
                 "acmpc/configs/circle_quick.yaml",
                 "acmpc/configs/ablation/f_new_default.yaml"):
        assert need in names, need
    assert not any("/" not in n and n.endswith(".py") for n in names), names  # no top-level module (cli.py)
    data = subprocess.run(["git", "ls-files", "assets", "configs"], cwd=ROOT, capture_output=True, text=True).stdout
    for f in data.split():  # every tracked data file, where the wheel installs it
        need = f.replace("assets/", "quadrace/assets/", 1).replace("configs/", "acmpc/configs/", 1)
        assert need in names, need
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/entry_points.txt")))
    assert "quadrace = quadrace_cli.main:main" in entry.decode().splitlines(), entry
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
    # the command line from the wheel's own files (`python -m quadrace`): every command module is packaged
    cli = subprocess.run([sys.executable, "-m", "quadrace", "bench", "--help"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and "mpc-accuracy" in cli.stdout, cli.stderr
    assert cli.stdout.startswith("Usage: quadrace bench "), cli.stdout


def test_every_declared_dependency_is_imported_by_the_package():
    """pyproject's run-time dependencies each appear as an import in quadrace/, acmpc/, hil/ or quadrace_cli/ (a
    declared package nothing imports is dead weight for every user; docs/dependencies.md says where each is used)."""
    import re
    import tomllib

    root = Path(__file__).resolve().parents[1]
    deps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["dependencies"]
    import_name = {"dm-env": "dm_env", "pyyaml": "yaml", "tensorboard": "torch.utils.tensorboard", "pillow": "PIL"}
    source = "\n".join(p.read_text() for folder in ("quadrace", "acmpc", "hil", "quadrace_cli")
                       for p in (root / folder).rglob("*.py"))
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



def test_python_dash_m_quadrace_runs_the_console_scripts_command_line():
    script = Path(sys.executable).parent / "quadrace"  # the installed console script (make setup: editable)
    if not script.exists():
        pytest.skip(f"no console script at {script}")
    for words in (["--help"], ["bench", "mpc", "--help"], ["train", "--help"]):
        runs = [subprocess.run(cmd + words, cwd=ROOT, capture_output=True, text=True, timeout=120,
                               env=dict(os.environ, COLUMNS="100")) for cmd in ([sys.executable, "-m", "quadrace"],
                                                                                [str(script)])]
        assert [r.returncode for r in runs] == [0, 0], runs[0].stderr + runs[1].stderr
        assert runs[0].stdout == runs[1].stdout and runs[0].stdout.startswith("Usage: quadrace "), words


@pytest.mark.parametrize("native, march", [(None, False), ("0", False), ("", False), ("1", True)])
def test_the_core_is_built_portable_unless_quadrace_native_asks_for_this_cpu(monkeypatch, native, march):
    """``-march=native`` (a wheel that may crash on another CPU) only with ``QUADRACE_NATIVE=1`` (setup.py)."""
    import runpy

    import setuptools

    seen = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kw: seen.update(kw))
    if native is None:
        monkeypatch.delenv("QUADRACE_NATIVE", raising=False)
    else:
        monkeypatch.setenv("QUADRACE_NATIVE", native)
    runpy.run_path(str(ROOT / "setup.py"))
    flags = seen["ext_modules"][0].extra_compile_args
    assert "-O3" in flags and ("-march=native" in flags) == march, flags
    assert not any(f.startswith(("-march", "-mtune", "-mcpu")) for f in flags if f != "-march=native"), flags


def _extras():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return project["dependencies"], project["optional-dependencies"]


def _names(reqs):
    import re

    return {re.split(r"[<>=!~ \[;]", r, maxsplit=1)[0].strip().lower() for r in reqs}


def test_the_base_install_carries_no_flight_stack_and_each_optional_package_is_in_the_extra_its_hint_names():
    from quadrace.extras import EXTRAS

    base, extras = _extras()
    assert not _names(base) & {"pymavlink", "mavsdk", "pyulog", "filterpy", "pyserial", "motioncapture"}, base
    for module, (extra, package) in EXTRAS.items():
        assert package in _names(extras[extra]), (module, extra, extras[extra])
    assert "quadrace[fly]" in extras["real"]  # a real vehicle flies through the same MAVLink stack
    features = sorted(set(extras) - {"all", "dev", "mpc-pytorch"})
    assert extras["all"] == [f"quadrace[{','.join(['fly', 'real', 'video', 'baselines', 'sb3'])}]"]
    assert sorted(["fly", "real", "video", "baselines", "sb3"]) == features
    assert "quadrace[all]" in extras["dev"]  # make setup (pip install -e '.[dev]') installs what every test needs
    assert '-e ".[dev]"' in (ROOT / "Makefile").read_text()


BLOCKER = """
import importlib.abc, sys
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {"pymavlink", "mavsdk", "pyulog", "filterpy", "serial", "motioncapture"}:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
sys.meta_path.insert(0, Blocker())
"""


@pytest.mark.parametrize("code,needle", [
    ("import hil.fly", "pip install 'quadrace[fly]' (or pip install pymavlink)"),
    ("import hil.mavlink_io", "pip install 'quadrace[fly]'"),
    ("from hil.ulog import read_ulog; read_ulog('x.ulg')", "pip install 'quadrace[fly]' (or pip install pyulog)"),
    ("from hil.mocap import MocapConfig, MocapFilter; MocapFilter(MocapConfig(url='vicon://h'))",
     "pip install 'quadrace[real]' (or pip install filterpy)"),
    ("from cli import main; main(['fly', '--hil', 'px4-sitl', '--dry-run'])", "pip install 'quadrace[fly]'"),
])
def test_a_flight_module_without_its_extra_is_a_one_line_error_naming_the_extra(code, needle):
    """Without the flight packages (hidden from import): the world, training, eval and export still import, and
    a flight feature says which extra to install, as one line (the CLI: exit 2, no traceback)."""
    prelude = BLOCKER + "import quadrace.env, acmpc.ppo, hil.export, hil.policy_rollout, quadrace_cli.main\n"
    wrapped = (prelude + "from quadrace.extras import MissingExtra\ntry:\n    " + code +
               "\nexcept MissingExtra as exc:\n    assert isinstance(exc, ImportError); print('MISSING', exc)\n")
    r = subprocess.run([sys.executable, "-c", wrapped], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    out = r.stdout + r.stderr
    assert "Traceback" not in out, out
    assert needle in out, out
    if "main([" in code:
        assert r.returncode == 2 and out.strip().splitlines()[-1].startswith("error: "), out
