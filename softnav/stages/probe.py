"""Stage ``probe``: the calibration run over the robot (simulated or real) -> probe.h5.

The sequence (:mod:`softnav.control.probe`): a seeded Sobol or Latin-hypercube design
over [0, u_max]^N with returns towards zero, each point held until the tracker pose
settles. The robot is reached over the same protocol clients as ``softnav track``: a
``--port`` (a real robot, or ``softnav pump-sim``), else the simulated robot of the
config (``plant``: the truth sweep of ``plant_config(cfg)``, run through the stage
cache) served in-process: on a pty in real time (``probe.realtime: true``) or, for fast
runs, on a fake clock through :class:`softnav.plant.direct.DirectLink` (same firmware,
same clients, no waiting).

A run that stops early (Ctrl-C, a device fault or reset, a dead link, a refused tracker
reading) vents the pump and writes what it has, status "aborted", beside the output
(``probe.aborted.h5``, never over a result), then raises :class:`ProbeAborted` (exit 1).
The output's ``true_deviations_json`` attribute (simulated robot only) records the rig's
true deviations (:func:`softnav.plant.deviations.truth_record`) for calibration checks.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from softnav.config import Config, pressure_ceiling_kpa
from softnav.errors import EXIT_INTERRUPTED, SoftnavError
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags
from softnav.stages.sweep import TruthStage
from softnav.stages.track import LabOptions, check_lab_options, open_publisher

log = logging.getLogger(__name__)

__all__ = ["ProbeAborted", "ProbeStage", "ProbeSummary"]


@dataclass(frozen=True)
class ProbeSummary(Summary):
    """A probe run: ``status`` "completed" or "aborted" and its ``message``, the design's
    ``points`` and how many ``settled``, the tracker ``readings`` logged, ``simulated`` True
    against the simulated robot."""

    name: str
    status: str
    message: str
    points: int
    settled: int
    readings: int
    seconds: float
    simulated: bool

    def line(self) -> str:
        """The status and message, the points settled of all, the readings and the duration."""
        return (
            f"{self.name}: probe {self.status} ({self.message}); {self.settled} of {self.points} points "
            f"settled, {self.readings} readings in {self.seconds:.1f} s -> {self.output}"
        )

    @property
    def failed(self) -> bool:
        """Some point did not settle within ``probe.hold_max_s`` (its row says ``settled`` 0)."""
        return self.settled < self.points


class ProbeAborted(SoftnavError):
    """The probe stopped early in the safe state (vented); the partial log is written.
    Exit code 1, or 130 when Ctrl-C stopped it."""

    exit_code = 1

    def __init__(self, message: str, summary: ProbeSummary) -> None:
        super().__init__(message)
        self.summary = summary
        if summary.message.startswith("interrupted"):  # softnav.control.probe.run_probe's Ctrl-C
            self.exit_code = EXIT_INTERRUPTED


class ProbeStage(Stage):
    """The calibration sequence against the (simulated) robot."""

    name = "probe"
    output = "probe.h5"
    # the probe depends on the workspace and the rig, not on the model: a recalibrated
    # robot: section (calibrated.yaml) keeps the probe's key
    sections = ("robot.u_max_kpa", "robot.geometry.n_chambers", "plant", "probe", "track")
    inputs = ("truth",)

    command_help = """Calibration run: a space-filling design over [0, u_max]^N, each point held until the
    tip pose settles (docs/probe.md).

    Exit codes: 0 completed; 1 stopped early (a device fault, a bad tracker reading: the
    pump is vented and the partial log written to ``*.aborted.h5``) or a point that did not
    settle; 2 bad input; 130 Ctrl-C (vented, the partial log written)."""
    config_help = "Config YAML (robot, plant, probe, track)."
    input_flags = flags(
        truth=Flag(
            ("--truth",),
            "Truth sweep of the simulated robot (default: computed for the plant config, cached beside -o).",
        )
    )
    output_flag = Flag(("-o", "--output"), "Output probe.h5.", ...)
    Options = LabOptions
    context_flags = flags(
        port=Flag(("--port",), "Serial port / URL of the robot (default: simulate in-process)."),
        progress=Flag(("--progress/--no-progress",), "Show a progress bar.", True),
    )

    def inputs_for(self, cfg: Config) -> tuple[str, ...]:
        """``truth``, plus ``truth_rom`` with ``plant.model: rom`` (the plant's reduced model)."""
        return self.inputs + (("truth_rom",) if cfg.plant.model == "rom" else ())

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> ProbeSummary:
        """Hold each point of the probe design on the robot of ``ctx.port`` (else the
        simulated one, on a pty with ``probe.realtime``, else on a fake clock) and write probe.h5.

        Raises
        ------
        ProbeAborted
            The run stopped early; the pump is vented and the log written to
            ``probe.aborted.h5``.
        """
        from softnav.control.probe import ProbeRun, probe_sequence, run_probe
        from softnav.plant.clients import PumpClient
        from softnav.plant.trackers import open_tracker
        from softnav.stages.track import end_sessions

        output = Path(output)
        n, u_max = cfg.robot.geometry.n_chambers, pressure_ceiling_kpa(cfg)
        points, phases = probe_sequence(n, u_max, cfg.probe)
        t_start = time.monotonic()
        tr = cfg.track
        opts: LabOptions = self.options_in(ctx)
        check_lab_options(opts, ctx)
        with contextlib.ExitStack() as stack:
            link, robot, clock, sleep, link_name, truth_sha = self._connect(cfg, inputs, output, ctx, stack)
            pump = PumpClient(link, tr.retries, tr.timeout_s, u_max_kpa=u_max)
            tracker = open_tracker(cfg, opts.tracker, link, clock)
            run = ProbeRun(cfg, pump, tracker, robot, clock=clock, sleep=sleep)
            sweep = inputs.get("truth") or (output.parent / TruthStage.output if ctx.port is None else None)
            run.publisher = open_publisher(cfg, opts, stack, Path(sweep) if sweep else None)
            try:
                status, message = run_probe(run, points, phases, bool(ctx.progress))
            finally:
                run.vent()
                end_sessions(pump, tracker)
        if status != "completed":  # "pump vented" only after an acknowledged VENT (or BYE)
            message = f"{message}; {pump.vent_report()}"
            log.warning("probe %s: %s", status, message)
        attrs = {
            "config_sha256": self.config_sha256(cfg),
            "link": link_name,
            "status": status,
            "message": message,
            "design": "sobol",  # softnav.control.probe.probe_design
            "seed": cfg.probe.seed,
            "simulated": robot is not None,
            "u_max_kpa": cfg.robot.u_max_kpa,
            "pressure_ceiling_kpa": u_max,  # u_max less the sensors' tolerance: the design's top
            "n_chambers": n,
            "truth_sha256": truth_sha,
            "true_deviations_json": _truth_json(cfg, getattr(robot.pump, "sensor_zero_kpa", None))
            if robot is not None
            else "",
            **tracker.stats(),
            **(run.publisher.finish() if run.publisher is not None else {}),
        }
        return self._write(cfg, run, attrs, output, time.monotonic() - t_start)

    def _connect(self, cfg: Config, inputs, output: Path, ctx: RunContext, stack: contextlib.ExitStack):
        """(link, robot or None, clock, sleep, link name, truth sha256)."""
        from softnav.plant.link import open_link

        if ctx.port is not None:
            from softnav.plant.server import frozen_heap

            stack.enter_context(frozen_heap())  # real time: no full collection of the loaded heap in the run
            return stack.enter_context(open_link(ctx.port)), None, time.monotonic, time.sleep, ctx.port, ""
        from softnav.stages.track import simulated_robot, truth_plant

        truth, trom = inputs.get("truth"), inputs.get("truth_rom")
        rom = Path(trom) if trom else None
        plant, truth_sha = truth_plant(
            cfg, Path(truth) if truth else None, output.parent, ctx, rom, blocking=not cfg.probe.realtime
        )
        if hasattr(plant, "close"):
            stack.callback(plant.close)
        if cfg.probe.realtime:
            robot = stack.enter_context(simulated_robot(cfg, plant))
            link = stack.enter_context(open_link(robot.path))
            return link, robot, time.monotonic, time.sleep, f"simulated pty {robot.path}", truth_sha
        from softnav.plant.direct import DirectLink, FakeClock
        from softnav.plant.rig import make_devices

        fake = FakeClock()
        pump, tracker = make_devices(cfg, plant, clock=fake)
        fake.devices = [pump, tracker]
        link = DirectLink([pump, tracker])
        return link, SimpleNamespace(pump=pump, tracker=tracker), fake, fake.sleep, "simulated (fake clock)", truth_sha

    def _write(self, cfg: Config, run, attrs: dict, output: Path, seconds: float) -> ProbeSummary:
        from softnav.io import schema

        points, stream = run.log.arrays()
        status = attrs["status"]
        target = output if status == "completed" else output.with_name(output.stem + ".aborted" + output.suffix)
        target.parent.mkdir(parents=True, exist_ok=True)
        schema.write_probe(target, schema.ProbeData(points=points, stream=stream, attrs=attrs))
        summary = ProbeSummary(
            output=target,
            name=cfg.name,
            status=status,
            message=attrs["message"],
            points=len(points["index"]),
            settled=int(np.sum(points["settled"])),
            readings=len(stream["time_s"]),
            seconds=seconds,
            simulated=bool(attrs["simulated"]),
        )
        if status != "completed":
            raise ProbeAborted(
                f"probe stopped ({attrs['message']}); log of {summary.points} points in {target}",
                summary,
            )
        return summary


def _truth_json(cfg: Config, sensor_zero_kpa=None) -> str:
    """The rig's truth record, with the zero (n,) kPa the probe's TARE took from the simulated
    pump's sensors (``sensor_zero_kpa``): what they read at atmosphere afterwards is their
    offset less it."""
    from softnav.plant.deviations import truth_record

    rec = truth_record(cfg)
    if sensor_zero_kpa is not None:
        rec["sensor_zero_kpa"] = [float(v) for v in sensor_zero_kpa]
    return json.dumps(rec, sort_keys=True)
