"""Stage ``calibrate``: probe.h5 + the config -> DIR/calibrated.yaml, DIR/calibration.json,
DIR/fig7_calibration.png/pdf (the fitting lives in :mod:`softnav.calibrate`).

calibrated.yaml holds what the calibration fitted and nothing else (an overlay: the
robot's material, fibre modulus and chamber gains, the registration, the play band) plus
``extends:``, the config it was fitted on. In a pipeline the later stages run with the
pipeline's config overlaid with it (:func:`softnav.config.overlay_config`), so a change
to any section of the config reaches them, calibrated or not."""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import yaml

from softnav.config import Config
from softnav.errors import InputError
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags, need

__all__ = ["CalibrateStage", "CalibrateSummary"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrateSummary(Summary):
    """A calibration: the numbers of fit and held-out probe points, ``rms_mm`` the tip
    position RMS (mm) before and after the fit (``fit_before``, ``fit_after``,
    ``held_out_before``, ``held_out_after``, None without held-out points; calibration.json
    has the same), ``seconds`` the fit's duration."""

    name: str
    fit_points: int
    held_out_points: int
    rms_mm: dict
    seconds: float

    def line(self) -> str:
        """The point counts and the fit RMS before -> after, with the held-out RMS where
        points were held out."""
        r = self.rms_mm
        held = (
            f", held-out {r['held_out_before']:.3f} -> {r['held_out_after']:.3f} mm"
            if r.get("held_out_after") is not None
            else ""
        )
        return (
            f"{self.name}: {self.fit_points} fit + {self.held_out_points} held-out points, "
            f"fit RMS {r['fit_before']:.3f} -> {r['fit_after']:.3f} mm{held} ({self.seconds:.1f} s) -> {self.output}"
        )


class CalibrateStage(Stage):
    """Least-squares fit of the FEM model (and the tracker registration) to probe data."""

    name = "calibrate"
    output = "calibrate"
    sections = ("robot", "solver", "calibrate")
    inputs = ("probe",)
    #: in a pipeline the stages after calibrate (sweep, lookup, track) run with the config
    #: overlaid with this file's fitted values
    config_output = "calibrated.yaml"

    command_help = "Fit the FEM model and the tracker registration to probe data (docs/calibration.md)."
    config_help = "Config YAML (robot, solver and calibrate: sections)."
    input_flags = flags(probe=Flag(("--probe",), "probe.h5 of softnav probe.", ...))
    output_flag = Flag(("-o", "--output"), "Output folder (calibrated.yaml, calibration.json, fig7).", ...)
    context_flags = flags(progress=Flag(("--progress/--quiet",), "One line per model evaluation on stderr.", True))

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> CalibrateSummary:
        """Fit the model to the probe of ``inputs["probe"]`` and replace the folder ``output``
        with calibration.json, calibrated.yaml (``extends:`` ``ctx.config_path``) and the figure.

        Raises
        ------
        InputError
            The fitted parameters give no valid robot: calibration.json and the figure are
            written, calibrated.yaml is not.
        """
        from softnav.calibrate.fit import calibrate, probe_set
        from softnav.calibrate.output import calibrated_overlay, calibration_json, shapes_for_figure
        from softnav.io.files import write_text
        from softnav.io.schema import read_probe
        from softnav.report.figures import fig7_calibration, save_figure

        probe_path = need(inputs, "probe", self.name)
        data = probe_set(cfg, read_probe(probe_path), probe_path)
        progress = _progress(ctx)
        res = calibrate(cfg, data, progress)
        output = Path(output)
        tmp = output.with_name(f".{output.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        try:
            summary = calibration_json(res, data, str(probe_path))
            write_text(tmp / "calibration.json", json.dumps(summary, indent=2) + "\n")
            invalid = None
            try:
                overlay = calibrated_overlay(cfg, res)
            except ValueError as e:  # the fitted robot is no valid config: keep the fit, say why
                invalid = _first_error(e)
            else:
                write_text(tmp / "calibrated.yaml", _overlay_text(cfg, overlay, probe_path, ctx.config_path, output))
            held = [i in set(res.hold_idx.tolist()) for i in range(len(data.pressure_kpa))]
            fig = fig7_calibration(
                data.position_mm,
                res.before.position_mm,
                res.after.position_mm,
                held,
                shapes_for_figure(res, data),
                data.axis,
                title=cfg.name,
            )
            save_figure(fig, tmp, "fig7_calibration")
            if output.exists():
                shutil.rmtree(output)
            os.replace(tmp, output)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if invalid is not None:
            raise InputError(
                f"calibrate: the fitted parameters give no valid robot ({invalid}); {output}/calibration.json "
                "and the figure are written, calibrated.yaml is not (free fewer parameters or tighten them)"
            )
        return CalibrateSummary(output, cfg.name, len(res.fit_idx), len(res.hold_idx), dict(res.rms), res.seconds)


def _overlay_text(cfg: Config, overlay: dict, probe_path: Path, config_path: Path | None, output: Path) -> str:
    """calibrated.yaml: the fitted values over the config they were fitted on (``extends``,
    relative to the output folder), so ``softnav track DIR/calibrated.yaml`` reads the
    config as it is now with the fit on top, never a stale copy of it."""
    from softnav.config import EXTENDS_KEY, OVERLAY_OF_KEY

    head = {OVERLAY_OF_KEY: cfg.name}
    if config_path is not None:
        head[EXTENDS_KEY] = os.path.relpath(Path(config_path).resolve(), Path(output).resolve())
    return (
        f"# softnav calibrate of {cfg.name} against {probe_path}: the fitted values only, over the config\n"
        + yaml.safe_dump(head | overlay, sort_keys=False)
    )


def _first_error(e: Exception) -> str:
    """The first message of a (pydantic) validation error, on one line."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.startswith(" ") and "further information" not in ln]
    return (lines[0] if lines else str(e).strip()).split(" [type=")[0]


def _progress(ctx: RunContext):
    """Progress lines on stderr unless ``ctx.progress`` is False."""
    if ctx.progress is False:
        return lambda line: log.info(line)
    import sys

    def echo(line: str) -> None:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()

    return echo
