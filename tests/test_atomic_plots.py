"""Plots are written atomically (quadrace.atomic.save_figure): a kill during a PNG write leaves the old plot."""

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from quadrace.atomic import save_figure
from quadrace.track import load_track
from quadrace.track_plot import plot_track

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_a_kill_during_a_plot_write_leaves_the_old_plot_whole(tmp_path):
    out = plot_track(load_track("circle"), tmp_path / "circle.png")
    before = out.read_bytes()
    assert before.startswith(PNG_MAGIC) and list(tmp_path.iterdir()) == [out]
    script = textwrap.dedent(f"""
        import os
        from quadrace.track import load_track
        from quadrace.track_plot import plot_track
        os.replace = lambda *a, **k: os._exit(9)  # killed after the temp file is written, before the rename
        plot_track(load_track("splits"), {str(out)!r})
    """)
    proc = subprocess.run([sys.executable, "-c", script], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                          capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()
    assert out.read_bytes() == before  # the finished plot, not a torn one (a temp file may be left beside it)
    assert all(p == out or re.fullmatch(r"\.circle\.png\..*\.tmp", p.name) for p in tmp_path.iterdir())


def test_save_figure_writes_exactly_the_named_path_in_the_suffix_format(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    assert save_figure(fig, tmp_path / "sub" / "a.png").read_bytes().startswith(PNG_MAGIC)
    assert save_figure(fig, tmp_path / "b.svg").read_text().lstrip().startswith("<?xml")
    assert save_figure(fig, tmp_path / "plain").read_bytes().startswith(PNG_MAGIC)  # not plain.png
    plt.close(fig)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.svg", "plain", "sub"]


def test_no_module_calls_savefig_but_the_atomic_helper():
    """One writer for every plot: a direct ``fig.savefig(path)`` would write in place again."""
    direct = [f"{p.relative_to(ROOT)}:{n}" for pkg in ("quadrace", "acmpc", "hil", "quadrace_cli")
              for p in sorted((ROOT / pkg).rglob("*.py")) if p.name != "atomic.py"
              for n, line in enumerate(p.read_text().splitlines(), 1) if ".savefig(" in line]
    assert direct == []
