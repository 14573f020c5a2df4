"""Stage ``teleop``: lookup.h5 + an input (gamepad, keyboard, CSV script) -> teleop.h5.

The paper's tele-operation (Sec. IV, Fig. 5): the input's 2-D deflection is a desired
velocity of the pointing point in the virtual camera's image plane (``teleop.speed_mm_s``
at full deflection), resolved by the track controller's Jacobian and QP, sent over the
pump protocol with the host safety check (the loop: :mod:`softnav.control.teleop`). The
robot is the simulated one of ``track`` (:func:`softnav.stages.track.truth_plant`,
:func:`softnav.stages.track.simulated_robot`) unless a port is given. teleop.h5 is the
track log plus ``/teleop/{input, camera_x, camera_y}`` (docs/schema.md).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config, pressure_ceiling_kpa
from softnav.errors import InputError, SoftnavError
from softnav.stages.base import Flag, RunContext, Stage, Summary, config_files, flags, need, option
from softnav.stages.track import LabOptions

log = logging.getLogger(__name__)

__all__ = ["TeleopAborted", "TeleopOptions", "TeleopStage", "TeleopSummary", "display_available", "open_source"]


@dataclass(frozen=True)
class TeleopSummary(Summary):
    """A tele-operation: ``status`` and ``message`` (how it ended), the steps logged, of
    them ``held_steps`` with the dead-man released, the duration and the input's name."""

    status: str
    message: str
    steps: int
    held_steps: int
    seconds: float
    source: str

    def line(self) -> str:
        """The input, status, message and duration, and the steps held by the dead-man."""
        return (
            f"teleop ({self.source}): {self.status} ({self.message}) in {self.seconds:.1f} s; "
            f"{self.held_steps} of {self.steps} steps held by the dead-man -> {self.output}"
        )


class TeleopAborted(SoftnavError):
    """The run stopped on a device fault, reset or dead link, a lost input (exit code 1) or a
    refused tracker reading (:data:`softnav.control.monitor.POSE_FAULTS`, exit code 3); the
    pump is vented, the log written."""

    exit_code = 1

    def __init__(self, message: str, summary: TeleopSummary) -> None:
        from softnav.control.monitor import POSE_FAULTS
        from softnav.stages.track import EXIT_POSE

        super().__init__(message)
        self.summary = summary
        if summary.status in POSE_FAULTS:
            self.exit_code = EXIT_POSE


def display_available() -> bool:
    """A display to open the live window on (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def open_source(spec: str, cfg: Config, cavity, window: bool):
    """(input source, live window or None) for ``--input SPEC``: gamepad, keyboard or a CSV path."""
    from softnav.control.teleop import GamepadInput, LiveWindow, ScriptedInput, read_script

    live = None
    if spec == "keyboard":
        if not window:
            raise InputError(
                "--input keyboard reads the arrow keys of the live window: needs a display, not --no-window"
            )
        live = LiveWindow(cfg, cavity)
        return live, live
    if window:
        live = LiveWindow(cfg, cavity)
    if spec == "gamepad":
        return GamepadInput(cfg.teleop.deadman_button, cfg.teleop.stick_deadzone), live
    path = Path(spec)
    if path.suffix.lower() != ".csv" and not path.exists():
        raise InputError(f"--input {spec!r}: expected gamepad, keyboard or a CSV file time_s,dx,dy")
    return ScriptedInput(read_script(path)), live


@dataclass(frozen=True)
class TeleopOptions(LabOptions):
    """The options of ``softnav teleop`` (the lab's devices: :class:`LabOptions`)."""

    source: str = option(
        "--input", help="gamepad, keyboard (window arrows) or CSV time_s,dx,dy.", default="", required=True
    )
    window: bool = option("--window/--no-window", help="Live camera window (when a display exists).", default=True)


class TeleopStage(Stage):
    """Tele-operation of the (simulated) robot from an operator input (a command, not a
    pipeline stage: it is interactive)."""

    name = "teleop"
    output = "teleop.h5"
    sections = ("robot", "cavity", "controller", "plant", "track", "teleop")
    inputs = ("lookup", "truth")

    Options = TeleopOptions
    command_help = """Tele-operate the robot: the stick moves the pointing point in the virtual camera image.

    Exit codes: 0 completed (the script's end, or teleop.max_duration_s); 1 the input or the
    window lost, or a device fault (the pump vented, the log written); 2 bad input;
    130 Ctrl-C."""
    config_help = "Config YAML (controller, plant, track, teleop)."
    input_flags = flags(
        lookup=Flag(("--lookup",), "lookup.h5 of the controller's model.", ...),
        truth=Flag(("--truth",), "Truth sweep of the simulated robot (default: computed)."),
    )
    output_flag = Flag(("-o", "--output"), "Output teleop.h5.", ...)
    context_flags = flags(
        port=Flag(("--port",), "Serial port / URL of the robot (default: simulate)."),
        progress=Flag(("--progress/--no-progress",), "Show a progress bar.", False),
    )

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``cavity.mesh_file`` of a mesh cavity: the controller's targets lie on it."""
        return config_files(cfg, ("cavity.mesh_file",), base_dir)

    def run(
        self,
        cfg: Config,
        inputs: Mapping[str, Path],
        output: Path,
        ctx: RunContext,
    ) -> TeleopSummary:
        """Drive the robot of ``ctx.port`` (else the simulated one on a pty) from the input
        ``--input`` with the controller on ``inputs["lookup"]``, until the script's end or
        ``teleop.max_duration_s``, and write teleop.h5.

        Raises
        ------
        TeleopAborted
            The run stopped on a device fault, reset or dead link; the pump is vented and
            the log written.
        """
        from softnav.control.controller import Controller, controller_params
        from softnav.geometry.cavity import cavity_from_config
        from softnav.hashing import file_hash
        from softnav.lookup.targets import load_table
        from softnav.stages.track import body_sweep, check_lab_options, open_publisher, simulated_robot, truth_plant

        output = Path(output)
        lookup_path = need(inputs, "lookup", self.name)
        cavity = cavity_from_config(cfg.cavity, ctx.base_dir)
        table = load_table(lookup_path, cavity)
        controller = Controller(table, cavity, controller_params(cfg))
        _ = (table.target_tree, table.pressure_tree, table.target_bounds, table.coarse_targets)
        opts: TeleopOptions = self.options_in(ctx)
        check_lab_options(opts, ctx)
        src, live = open_source(opts.source, cfg, cavity, opts.window and display_available())
        # a script ends at its last row's time (on the loop's clock; late steps shift it), a
        # live input at teleop.max_duration_s; the step count only bounds the loop
        duration = min(getattr(src, "duration_s", math.inf), cfg.teleop.max_duration_s)
        n_steps = max(1, math.ceil(duration * cfg.track.rate_hz - 1e-9))
        truth_sha = ""
        try:
            with contextlib.ExitStack() as stack:
                robot = None
                if ctx.port is None:
                    truth = inputs.get("truth")
                    plant, truth_sha = truth_plant(cfg, Path(truth) if truth else None, output.parent, ctx)
                    robot = stack.enter_context(simulated_robot(cfg, plant))
                    url = robot.path
                else:  # real time: no full collection of the loaded heap in the run
                    from softnav.plant.server import frozen_heap

                    stack.enter_context(frozen_heap())
                    url = ctx.port
                attrs = {
                    "config_sha256": self.config_sha256(cfg),
                    "lookup_sha256": file_hash(lookup_path),
                    "truth_sha256": truth_sha,
                    "link": ctx.port if ctx.port is not None else f"simulated pty {url}",
                    "trajectory_points": 0,
                    "unreachable_points": 0,
                }
                publisher = open_publisher(cfg, opts, stack, body_sweep(inputs, output, ctx))
                summary = _run_on_link(
                    cfg, controller, cavity, url, robot, src, live, n_steps, ctx, output, attrs, opts, publisher
                )
        finally:
            src.close()
            if live is not None and live is not src:
                live.close()
        if summary.status not in ("completed", "interrupted"):
            raise TeleopAborted(f"teleop stopped ({summary.status}): {summary.message}", summary)
        return summary


def _run_on_link(
    cfg, controller, cavity, url, robot, src, live, n_steps, ctx, output: Path, attrs, opts=None, publisher=None
) -> TeleopSummary:
    import numpy as np

    from softnav.control.loop import TrackLog, device_events
    from softnav.control.teleop import DEADMAN, TeleopLoop, run_teleop
    from softnav.io import schema
    from softnav.plant.clients import PumpClient
    from softnav.plant.link import open_link
    from softnav.plant.trackers import open_tracker
    from softnav.stages.track import end_sessions

    t_start = time.monotonic()
    log_ = TrackLog(cfg.robot.geometry.n_chambers)
    tr = cfg.track
    with open_link(url) as link:
        pump = PumpClient(link, tr.retries, tr.timeout_s, u_max_kpa=pressure_ceiling_kpa(cfg))
        tracker = open_tracker(cfg, opts.tracker if opts is not None else None, link)
        tl = TeleopLoop(cfg, controller, cavity, pump, tracker, robot, log_, src, live)
        tl.loop.publisher = publisher
        try:
            status, message = run_teleop(tl, n_steps, bool(ctx.progress))
        finally:
            tl.vent()
            end_sessions(pump, tracker)
    if status != "completed":  # "pump vented" only after an acknowledged VENT (or BYE)
        message = f"{message}; {pump.vent_report()}"
    log_.event(time.monotonic() - tl.loop.t0, "stop", f"{status}: {message}")
    track = schema.TrackData(
        steps=log_.steps(),
        events=device_events(log_, robot, tl.loop.t0),
        attrs={
            **attrs,
            "status": status,
            "message": message,
            "rate_hz": tr.rate_hz,
            "u_max_kpa": cfg.robot.u_max_kpa,
            "n_chambers": cfg.robot.geometry.n_chambers,
            **{f"monitor_{k}": v for k, v in tl.loop.monitor.margins().items()},
            **tl.loop.clock_stats(),
            **(publisher.finish() if publisher is not None else {}),
        },
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    schema.write_teleop(output, schema.TeleopData(track=track, teleop=tl.record.arrays()))
    held = int(np.sum(np.asarray(track.steps["status"]) == DEADMAN))
    return TeleopSummary(
        output=output,
        status=status,
        message=message,
        steps=track.n_steps,
        held_steps=held,
        seconds=time.monotonic() - t_start,
        source=getattr(src, "name", "input"),
    )
