"""Stage ``sweep``: the robot, solver and sweep sections -> sweep.h5 (parallel, resumable FEM sweep)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags
from softnav.sweep.engine import SWEEP_SECTIONS

__all__ = ["SweepStage", "SweepSummary", "TruthStage"]


@dataclass(frozen=True)
class SweepSummary(Summary):
    """A sweep: its grid points solved now, resumed from the journal and not converged, the
    symmetry copies and samples stored, the throughput and the executor's workers and peak
    memory; ``up_to_date`` when the output was already complete (nothing solved)."""

    name: str
    up_to_date: bool
    n_points: int
    n_failed: int = 0
    n_resumed: int = 0
    n_computed: int = 0
    n_derived: int = 0
    n_samples: int = 0
    points_per_second: float = 0.0
    wall_seconds: float = 0.0
    executor: str = ""
    workers: int = 0
    peak_rss_parent_mb: float = 0.0
    peak_rss_worker_mb: float = 0.0
    #: the table's error at the held-out points (sweep.h5 ``holdout_*``; NaN: none)
    holdout_points: int = 0
    holdout_position_max_mm: float = float("nan")
    holdout_axis_max_deg: float = float("nan")

    def line(self) -> str:
        """The point counts (now, resumed, not converged), copies, samples and throughput,
        and the table's held-out error; or that the output was up to date."""
        if self.up_to_date:
            return f"{self.output}: up to date ({self.n_points} points); use --restart to recompute"
        table = ""
        if self.holdout_points and math.isfinite(self.holdout_position_max_mm):
            table = (
                f"; table held-out error max {self.holdout_position_max_mm:.3f} mm / "
                f"{self.holdout_axis_max_deg:.3f} deg ({self.holdout_points} points)"
            )
        return (
            f"{self.name}: {self.n_points} points solved ({self.n_computed} now, {self.n_resumed} resumed), "
            f"{self.n_failed} not converged, {self.n_derived} symmetry copies -> {self.n_samples} samples; "
            f"{self.points_per_second:.2f} points/s on {self.workers} {self.executor} worker(s){table} -> {self.output}"
        )

    @property
    def failed(self) -> bool:
        """Some grid point did not converge (its samples are stored with ``converged`` 0)."""
        return self.n_failed > 0


def sweep(cfg: Config, output: Path, ctx: RunContext) -> SweepSummary:
    """Run (or resume) the sweep of ``cfg`` into ``output`` (softnav.sweep.engine)."""
    from softnav.sweep.engine import run_sweep

    return _summary(cfg, output, run_sweep(cfg, output, **_engine_options(ctx)))


def _engine_options(ctx: RunContext) -> dict:
    """The engine's runtime options from the stage context (one place for both sweeps)."""
    return {
        "resume": ctx.resume,
        "progress": ctx.progress,
        "workers": ctx.workers,
        "scheduler": ctx.scheduler,
        "on_mismatch": "restart" if ctx.replace_stale else "refuse",
    }


def _summary(cfg: Config, output: Path, s: dict) -> SweepSummary:
    keep = {k: v for k, v in s.items() if k in SweepSummary.__dataclass_fields__ and k != "output"}
    return SweepSummary(output=Path(output), name=cfg.name, **keep)


class SweepStage(Stage):
    """The FEM sweep of the controller's model over the pressure grid."""

    name = "sweep"
    output = "sweep.h5"
    sections = SWEEP_SECTIONS

    command_help = """Parallel, resumable FEM sweep over the pressure grid into HDF5.

    Each point starts from a converged neighbour (continuation with the tangent
    predictor). Finished points are journaled next to OUTPUT, so a killed sweep
    continues with --resume (the default); --restart discards them.
    """
    config_help = "Config YAML (sweep: section)."
    output_flag = Flag(("-o", "--output"), "Output HDF5 file.", ...)
    context_flags = flags(
        workers=Flag(("--workers",), "Local worker processes (default: cores)."),
        scheduler=Flag(("--scheduler",), "Dask scheduler address tcp://HOST:PORT."),
        resume=Flag(("--resume/--restart",), "Continue an interrupted sweep, or start over.", True),
    )

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> SweepSummary:
        """The sweep of ``cfg`` into ``output``; every sector solved (:func:`sector_sweep`) when
        ``sweep.symmetry_copies`` is off (N > 2) or ``sweep.common_levels`` is set, else
        :func:`sweep` (the grid over ``sweep.chambers``, rotation copies where configured)."""
        layers = cfg.sweep.common_levels if cfg.robot.geometry.n_chambers > 2 else None
        if (not cfg.sweep.symmetry_copies and cfg.robot.geometry.n_chambers > 2) or layers is not None:
            # no copies (a calibrated model with unequal chamber gains, or by choice): every
            # sector (chambers k, k+1) is solved, as for the fabricated robot's truth sweep,
            # so that the table still covers the whole workspace; with sweep.common_levels
            # the common-mode layers too (the open-loop feedforward's forward map needs them)
            return sector_sweep(cfg, output, ctx, layers)
        return sweep(cfg, output, ctx)


class TruthStage(Stage):
    """The simulated robot's own FEM sweep: the sweep of ``plant_config(cfg)`` (the robot
    the plant section describes). The one cache of a truth sweep: ``softnav run`` runs it
    as an implicit stage, and ``softnav track`` / ``pump-sim`` without ``--truth`` run it
    through the same cache (softnav.stages.cache.run_cached)."""

    name = "truth"
    output = "truth_sweep.h5"
    sections = ("robot", "solver", "sweep", "plant")
    implicit = True

    def key_sections(self, cfg: Config) -> dict[str, str]:
        """The sweep's sections of ``plant_config(cfg)`` (the simulated robot), plus
        ``plant.common_levels`` where it is set."""
        from softnav.hashing import content_hash, section_hashes
        from softnav.plant.fem_plant import plant_config

        keys = section_hashes(plant_config(cfg), SWEEP_SECTIONS)
        if cfg.plant.common_levels is not None:  # only when set: existing truth caches keep their keys
            keys["plant.common_levels"] = content_hash(cfg.plant.common_levels)
        return keys

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> SweepSummary:
        """The sweep of ``plant_config(cfg)``: per sector (:func:`sector_sweep`) when the plant
        has its own robot (``plant.robot``), ``plant.common_levels``, or no symmetry copies
        (``sweep.symmetry_copies: false``, N > 2), else :func:`sweep`."""
        from softnav.plant.fem_plant import plant_config

        pc = plant_config(cfg)
        asymmetric = not pc.sweep.symmetry_copies and pc.robot.geometry.n_chambers > 2
        if cfg.plant.robot is not None or cfg.plant.common_levels is not None or asymmetric:
            # the absolute simulated robot is not N-fold symmetric; common-mode layers are
            # solved per sector; a plant of the model's robot without symmetry copies (a
            # calibrated config: unequal chamber gains) needs every sector solved too, or the
            # sectors other than sweep.chambers hold only their single-chamber samples
            return sector_sweep(pc, output, ctx, cfg.plant.common_levels)
        return sweep(pc, output, ctx)


def sector_sweep(cfg: Config, output: Path, ctx: RunContext, common_levels: int | None = None) -> SweepSummary:
    """The sweep of every sector of ``cfg``'s robot, none copied (softnav.sweep.sectors),
    with the common-mode layers of ``common_levels`` (the truth sweep's)."""
    from softnav.plant.deviations import sector_configs
    from softnav.sweep.sectors import run_sector_sweeps

    return _summary(cfg, output, run_sector_sweeps(sector_configs(cfg, common_levels), output, **_engine_options(ctx)))
