"""Stage ``nominal``: the controller's *uncalibrated* model, tracked closed- and open-loop
against the robot, so that ``report`` can put the nominal and the calibrated model side by
side (issue 13 item 6: stats.json ``closed_loop_nominal``, ``open_loop_nominal``).

In a pipeline it sits after ``probe`` and before ``calibrate``: it runs with the config as
written (``calibrate`` hands the stages after it ``calibrated.yaml``). It runs, into its
output folder ``nominal/``, the very stages the calibrated model goes through:

* ``sweep.h5`` (:class:`~softnav.stages.sweep.SweepStage`), ``lookup.h5``
  (:class:`~softnav.stages.lookup.LookupStage`),
* ``track.h5`` (:class:`~softnav.stages.track.TrackStage`, closed loop as configured),
* ``track_open.h5`` (:class:`~softnav.stages.open_loop.OpenLoopStage`, feedforward),

each through the stage cache (:func:`softnav.stages.cache.run_cached`, stamps beside each
file), so a run that stopped in its track keeps its sweep. The simulated robot is the
pipeline's (the ``truth`` input).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config
from softnav.hashing import section_hashes
from softnav.stages.base import RunContext, Stage, Summary
from softnav.stages.lookup import LookupStage
from softnav.stages.open_loop import OpenLoopStage
from softnav.stages.rom import RomStage
from softnav.stages.sweep import SweepStage
from softnav.stages.track import TrackStage

__all__ = ["NominalStage", "NominalSummary"]


@dataclass(frozen=True)
class NominalSummary(Summary):
    """The nominal model's RMS pointing error (mm) over the tracking phase, closed and open
    loop, as the tracker measured it and as it truly was (``true_error_mm``)."""

    name: str
    closed_loop_rms_mm: float
    open_loop_rms_mm: float
    closed_loop_true_rms_mm: float
    open_loop_true_rms_mm: float

    def line(self) -> str:
        """The closed- and open-loop RMS errors, each with its true RMS."""
        return (
            f"{self.name} (nominal model): closed loop RMS {self.closed_loop_rms_mm:.2f} mm "
            f"(true {self.closed_loop_true_rms_mm:.2f}), open loop RMS {self.open_loop_rms_mm:.2f} mm "
            f"(true {self.open_loop_true_rms_mm:.2f}) -> {self.output}/"
        )


def _parts() -> tuple[Stage, Stage, Stage, Stage]:
    return SweepStage(), LookupStage(), TrackStage(), OpenLoopStage()


class NominalStage(Stage):
    """sweep + lookup + closed-loop and open-loop track of the config's own (nominal) model."""

    name = "nominal"
    output = "nominal"
    inputs = ("truth",)

    #: the union of the sections of the stages it runs (and the reduced model's with
    #: ``controller.jacobian: online``: :meth:`key_sections`)
    sections = tuple(dict.fromkeys(SweepStage.sections + LookupStage.sections + OpenLoopStage.sections))

    def key_sections(self, cfg: Config) -> dict[str, str]:
        """The sections of the stages it runs for ``cfg``: with ``controller.jacobian:
        online`` it builds the nominal model's reduced model, so ``rom`` is in the key."""
        online = RomStage.sections if cfg.controller.jacobian == "online" else ()
        return section_hashes(cfg, dict.fromkeys(self.sections + online))

    def inputs_for(self, cfg: Config) -> tuple[str, ...]:
        """``truth``, and ``truth_rom`` with the reduced-model plant (``plant.model: rom``);
        the controller's own reduced model (``controller.jacobian: online``) is built here,
        from the nominal sweep."""
        return self.inputs + (("truth_rom",) if cfg.plant.model == "rom" else ())

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """The config files the stages it runs read (the mesh cavity, the trajectory CSV)."""
        out: dict[str, Path] = {}
        for s in _parts():
            out.update(s.files(cfg, base_dir))
        return out

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> NominalSummary:
        """Run sweep, lookup, (with ``controller.jacobian: online``) rom, track and the
        open-loop track into the folder ``output``, each through the stage cache, against the
        robot of ``inputs["truth"]``; the summary holds the RMS errors of both tracks."""
        from softnav.stages.cache import run_cached

        sweep_st, lookup_st, track_st, open_st = _parts()
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        truth = {k: Path(inputs[k]) for k in ("truth", "truth_rom") if k in inputs}
        sweep = run_cached(sweep_st, cfg, {}, out / sweep_st.output, ctx)
        lookup = run_cached(lookup_st, cfg, {"sweep": sweep.output}, out / lookup_st.output, ctx)
        if cfg.controller.jacobian == "online":  # the nominal model's own reduced model
            rom = RomStage()
            truth["rom"] = run_cached(rom, cfg, {"sweep": sweep.output}, out / rom.output, ctx).output
        closed = run_cached(track_st, cfg, {"lookup": lookup.output} | truth, out / track_st.output, ctx)
        opened = run_cached(open_st, cfg, {"lookup": lookup.output} | truth, out / open_st.output, ctx)
        c, o = _track_rms(closed.output), _track_rms(opened.output)
        return NominalSummary(out, cfg.name, c[0], o[0], c[1], o[1])


def _track_rms(path: Path) -> tuple[float, float]:
    """(measured, true) RMS pointing error of a track.h5 over its tracking phase."""
    import numpy as np

    from softnav.control.loop import tracking_mask
    from softnav.io import schema

    steps = schema.read_track(path).steps
    keep = tracking_mask(steps["status"])

    def rms(x) -> float:
        v = np.asarray(x, dtype=float)[keep]
        v = v[np.isfinite(v)]
        return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")

    return rms(steps["error_mm"]), rms(steps["true_error_mm"])
