"""What ``quadrace eval`` is asked to do (``EvalArgs``), its one definition: each field carries its option's flag,
help and type (``quadrace.command_support.option_field``), the ``eval`` command builds its click options from the
fields, and ``validate`` refuses combinations that would silently ignore an option. Light to import (no torch):
the CLI reads it at start-up. The ``--mpc-*`` options are the tracking MPC's own (``TrackingSettings``, built by
``quadrace_cli.evaluate.tracking_mpc_options``) and arrive here as ``tracking``."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import click

from acmpc.controller_registry import ControllerChoice, controller_help, controller_names
from quadrace import ConfigError
from quadrace.command_support import AERO_CHOICE, FiniteFloatRange, OutFile, OutFolder, option_field

CAMERAS = ("chase", "top", "fpv", "gate")


@dataclass
class EvalArgs:
    # the option order of `quadrace eval --help` (the --mpc-* options sit after --gust, the command's own)
    controller: str | None = option_field(None, "which controller flies (default: the run's): " + controller_help(),
                                          type=ControllerChoice())
    reference: str | None = option_field(None, "a controller built from a reference: the reference to track "
                                         "(quadrace plan TRACK --out F)")
    policy: str | None = option_field(None, "a shipped policy's name or an export (.qpol) instead of a run: the "
                                      "file a flight loads, flown batched in our world (--model default realistic)")
    sb3: str | None = option_field(None, "a Stable-Baselines3 model (.zip, model.save) instead of a run, flown on "
                                   "--track (required) on the same starts and metrics (--model default nominal); a "
                                   "run argument ending in .zip is the same")
    sb3_normalize: str | None = option_field(None, "--sb3: the VecNormalize statistics it was trained with "
                                             "(VecNormalize.save's .pkl), so it sees observations as in training")
    start_cube: float | None = option_field(None, "side (m) of the start-position cube [the run's / 1]",
                                            type=FiniteFloatRange(0.0, 1000.0))
    chunk: int = option_field(1024, "--controller: drones flown together (10,000 episodes run as "
                              "ceil(10,000 / chunk) batches)", type=click.IntRange(1, 100_000))
    out_dir: str | None = option_field(None, "--controller: folder for plots and eval.json [the run's]",
                                       flag="--out", type=OutFolder())
    pos_drift: float | None = option_field(None, "--controller / --policy: an estimator's correlated position "
                                           "error on what the policy sees (std per axis, m; 0.3 s correlation), "
                                           "e.g. 0.1 for PX4's EKF2 at race speed (docs/hil.md)",
                                           type=FiniteFloatRange(0.0, 1.0))
    gust: str | None = option_field(None, "--controller: a world-frame force region 'FX,FY,FZ@ZMIN:ZMAX' (N, m) on "
                                    "every drone, e.g. the paper's vertical-track gust '11.5,0,0@8:10'")
    l1_unmatched_ff: bool = option_field(False, "l1mpc: mode B, also feed the L1 element's unmatched (sideways) "
                                         "disturbance estimate into the MPC's prediction (docs/baselines.md) "
                                         "[mode A: thrust channel only]")
    track: str | None = option_field(None, "evaluate on another track (same task type)")
    episodes: int = option_field(64, "deterministic episodes (starts) to fly", type=click.IntRange(1, 1_000_000))
    aero: str | None = option_field(None, "simulator [the run's]", flag="--model", type=AERO_CHOICE)
    seed: int = option_field(12345, "seed of the starts", type=click.IntRange(0, 2**32 - 1))
    video: str | None = option_field(None, "also render the first --video-episodes episodes to this .mp4/.gif",
                                     type=OutFile("eval.mp4"))
    video_episodes: int = option_field(2, "episodes the video shows", type=click.IntRange(1, 64))
    camera: str = option_field("chase", "the video's camera", choices=CAMERAS)
    fps: float = option_field(50.0, "video frame rate", type=FiniteFloatRange(0.0, 1000.0, min_open=True))
    matrix: bool = option_field(False, "transfer matrix: the same starts on nominal, realistic, realistic + 40 ms "
                                "latency, + PX4's rate loop, + PX4's estimator error, and plants drawn from "
                                "--profile; writes eval_matrix.json / .png")
    profile: str | None = option_field(None, "randomization profile of the matrix (assets/randomization/<name>.yaml "
                                       "or a path) [default: the run's training profile, else transfer]")
    nproc: int = option_field(1, "ranks flying the --chunk batches in parallel (torchrun, Gloo; same result as one "
                              "process); implies the chunked controller evaluation", type=click.IntRange(1, 256))
    as_json: bool = option_field(False, "print the summary as JSON", flag="--json")
    # set by code, not options
    run: str | None = option_field(None, "the run folder argument", command_line=False)
    tracking: Any = option_field(None, "acmpc.baselines.tracking_mpc.TrackingSettings from the --mpc-* options "
                                 "(None: not given)", command_line=False)

    def __post_init__(self):
        if self.sb3 is None and self.run is not None and self.run.lower().endswith(".zip"):  # never a run folder
            self.sb3, self.run = self.run, None

    @property
    def by_reference(self) -> bool:
        """The controller is one built from a reference (mpc, l1mpc, ...)."""
        return self.controller in controller_names("reference")

    @property
    def chunked(self) -> bool:
        """The chunked evaluation of ``acmpc.evaluate.evaluate_controller`` (else: a run's own ``evaluate``)."""
        return any(v is not None for v in (self.controller, self.reference, self.start_cube, self.gust,
                                           self.pos_drift, self.policy, self.sb3)) or self.nproc != 1 \
            or "LOCAL_RANK" in os.environ  # a torchrun rank of `eval --nproc N`

    def validate(self) -> None:
        """Refuse what would ignore an option or fly something other than asked (ConfigError -> exit 2)."""
        if self.sb3_normalize is not None and self.sb3 is None:
            raise ConfigError("--sb3-normalize is for --sb3 MODEL.zip")
        if self.sb3 is not None and any(v is not None for v in (self.run, self.controller, self.reference,
                                                                 self.policy)):
            raise ConfigError("--sb3 flies a Stable-Baselines3 model: drop the run folder / --controller / "
                              "--reference / --policy")
        if self.policy is not None and any(v is not None for v in (self.run, self.controller, self.reference)):
            raise ConfigError("--policy flies an export: drop the run folder / --controller / --reference")
        if self.nproc != 1 and (self.video or self.matrix):
            raise ConfigError("--nproc flies the chunked evaluation; --video and --matrix run in one process")
        reference_names = "|".join(controller_names("reference"))
        if self.chunked:
            if self.video or self.matrix:
                raise ConfigError("--video and --matrix work on a run folder alone (without --controller/"
                                  "--reference/--start-cube)")
            if self.controller is None and self.run is None and self.policy is None and self.sb3 is None:
                raise ConfigError(f"--reference needs --controller {reference_names}" if self.reference else
                                  f"give a run folder, or --controller {reference_names} --reference ref.npz")
            if self.by_reference and self.run is not None:
                raise ConfigError(f"--controller {self.controller} flies a reference, not a run: drop '{self.run}'")
        elif self.run is None:
            raise ConfigError(f"give a run folder, or --controller {reference_names} --reference ref.npz")
        if self.tracking is not None and not self.by_reference:
            raise ConfigError(f"--mpc-lead / --mpc-model / --mpc-thrust-fraction / --mpc-clock / --mpc-coast are "
                              f"for --controller {reference_names}, not {self.controller or 'a run'}")
        if self.l1_unmatched_ff and self.controller != "l1mpc":
            raise ConfigError(f"--l1-unmatched-ff is for --controller l1mpc, not {self.controller or 'a run'}")
        if self.matrix and (self.track or self.aero):
            raise ConfigError("--matrix chooses the models itself and uses the run's track; drop --track/--model")
