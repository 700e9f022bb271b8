"""Builds the native MPC core ``acmpc/csrc/diffmpc.cpp`` as the extension module ``acmpc._diffmpc`` and the world's
physics substep ``quadrace/csrc/substep.cpp`` as ``quadrace._substep`` (pybind11; the world runs without it, on its
numpy step, slower); everything else about the package is in pyproject.toml.

The default build is portable (the compiler's baseline instruction set: a wheel built here runs on any x86-64 /
aarch64 machine). ``QUADRACE_NATIVE=1`` adds ``-march=native`` (this CPU's instructions: faster here, may crash
elsewhere, and results may differ from the portable build in the last bits, FMA; docs/mpc.md has the speed);
``CXX`` picks the compiler.
"""

import hashlib
import os
import shlex
import shutil
from pathlib import Path

from pybind11.setup_helpers import Pybind11Extension, build_ext
from setuptools import setup

HERE = Path(__file__).resolve().parent
SRC = "acmpc/csrc/diffmpc.cpp"
# -fno-wrapv undoes Python's -fwrapv: signed-overflow wrapping blocks loop optimizations, and with it the results
# differed from the earlier g++ -O3 build in the last bit; without it they are bit-identical
FLAGS = ["-O3", "-fno-math-errno", "-fno-wrapv"]
if os.environ.get("QUADRACE_NATIVE", "0") not in ("", "0"):
    FLAGS.append("-march=native")
SHA = hashlib.sha256((HERE / SRC).read_bytes()).hexdigest()
WORLD_SRC = "quadrace/csrc/substep.cpp"
WORLD_SHA = hashlib.sha256((HERE / WORLD_SRC).read_bytes()).hexdigest()


class BuildExt(build_ext):
    """pybind11's build_ext, with one clear line when there is no C++ compiler."""

    def build_extensions(self):
        cxx = getattr(self.compiler, "compiler_cxx", None) or ["c++"]
        cxx = shlex.split(cxx) if isinstance(cxx, str) else cxx
        if shutil.which(cxx[0]) is None:
            raise SystemExit(f"quadrace: building its MPC core needs a C++17 compiler and '{cxx[0]}' was not "
                             "found: install one (Debian/Ubuntu: apt-get install g++) or set CXX=...")
        super().build_extensions()


setup(
    ext_modules=[Pybind11Extension("acmpc._diffmpc", [SRC], cxx_std=17, extra_compile_args=FLAGS,
                                   define_macros=[("QUADRACE_SOURCE_SHA", f'"{SHA}"')]),
                 # -ffp-contract=off: no fused multiply-adds, every operation rounds as in the numpy step
                 Pybind11Extension("quadrace._substep", [WORLD_SRC], cxx_std=17,
                                   extra_compile_args=FLAGS + ["-ffp-contract=off"],
                                   define_macros=[("QUADRACE_SOURCE_SHA", f'"{WORLD_SHA}"')])],
    cmdclass={"build_ext": BuildExt},
)
