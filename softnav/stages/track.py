"""Stage ``track``: lookup.h5 (+ the simulated robot's truth sweep) -> track.h5.

The figure-eight (``cfg.trajectory``) on the cavity surface S is followed by the
FEM-lookup controller on lookup.h5, with the tip pose fed back from the tracker and the
pressures sent as absolute pump setpoints, at ``cfg.track.rate_hz`` in real time
(the loop itself: :mod:`softnav.control.loop`). Without a port the simulated robot
(:mod:`softnav.plant.fem_plant` on the truth sweep of ``plant_config(cfg)``) is served on
a pseudo-terminal in a background thread.

The run ends after the trajectory (or ``cfg.track.max_steps``), on Ctrl-C (status
"interrupted"), on a device refusal or fault ("fault"), a device reboot ("device_reset")
or a dead link ("link_error"), or on a tracker reading the host refuses (``bad_pose``, ``stale_pose``,
``pose_jump``, ``clock_jump``, ``tracker_frozen``, ``innovation``, ``innovation_drift``) or
a pointing error that stays above ``track.max_error_mm`` (``tracking_error``):
:class:`softnav.control.monitor.TrackerMonitor`, exit code 3; its largest test
statistics over the run are the ``monitor_*`` attributes of track.h5. In every case the
pump is vented and the log so far is written; all but "interrupted" raise
:class:`TrackAborted` after writing it beside the output (``track.aborted.h5``), never
over a result. See docs/track.md.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from softnav.config import Config, pressure_ceiling_kpa, resolve_file
from softnav.errors import InputError, SoftnavError
from softnav.stages.base import Flag, RunContext, Stage, Summary, config_files, flags, need, option
from softnav.stages.rom import TruthRomStage
from softnav.stages.sweep import TruthStage

log = logging.getLogger(__name__)

__all__ = [
    "LabOptions",
    "TrackAborted",
    "TrackStage",
    "TrackSummary",
    "body_sweep",
    "check_lab_options",
    "open_publisher",
    "reference_path",
    "simulated_robot",
    "truth_plant",
]


@dataclass(frozen=True)
class TrackSummary(Summary):
    """A track run: ``status`` and ``message`` (how it ended), the steps logged (of them
    ``approach_steps`` before tracking began), the RMS and maximum pointing error (mm) over
    the tracking steps as measured and as true, the loop's deadline ``overruns``, the
    trajectory's ``unreachable_points`` (outside the sampled workspace)."""

    name: str
    status: str
    message: str
    steps: int
    rms_error_mm: float
    max_error_mm: float
    true_rms_error_mm: float
    true_max_error_mm: float
    overruns: int
    seconds: float
    unreachable_points: int = 0
    approach_steps: int = 0

    def line(self) -> str:
        """The status, message and duration, the measured pointing error's RMS and maximum."""
        return (
            f"{self.name}: {self.status} ({self.message}) in {self.seconds:.1f} s; pointing error "
            f"RMS {self.rms_error_mm:.2f} mm, max {self.max_error_mm:.2f} mm -> {self.output}"
        )


#: exit code of ``softnav track`` for a stop on a device fault, reset or dead link
EXIT_DEVICE = 1
#: exit code for a safe stop on a refused tracker reading (bad_pose, stale_pose, pose_jump)
EXIT_POSE = 3


class TrackAborted(SoftnavError):
    """The loop stopped in the safe state (vented) before the end; the log is written.

    Attributes
    ----------
    summary : TrackSummary
        What :meth:`TrackStage.run` would have returned.
    exit_code : int
        :data:`EXIT_POSE` for the host's pose checks, else :data:`EXIT_DEVICE`.
    """

    def __init__(self, message: str, summary: TrackSummary) -> None:
        from softnav.control.loop import POSE_FAULTS

        super().__init__(message)
        self.summary = summary
        self.exit_code = EXIT_POSE if summary.status in POSE_FAULTS else EXIT_DEVICE


def reference_path(cfg: Config, cavity, trajectory: Path | None = None, base_dir: Path | None = None) -> np.ndarray:
    """The target points on S (R, 3) mm: ``cfg.trajectory``, or a CSV file that replaces it."""
    from softnav.geometry.trajectory import reference_path as path_of

    t = cfg.trajectory
    csv = (
        trajectory
        if trajectory is not None
        else (resolve_file(t.csv_file, base_dir) if t.kind == "csv" and t.csv_file else None)
    )
    try:
        return path_of(t, cavity, csv)
    except ValueError as exc:
        raise InputError(f"trajectory: {exc}") from None


def truth_plant(
    cfg: Config,
    truth_path: Path | None,
    cache_dir: Path,
    ctx: RunContext = RunContext(),
    rom_path: Path | None = None,
    blocking: bool = False,
):
    """(plant, sha256 of its sweep file): the FemPlant of the truth sweep at ``truth_path``,
    or of the truth sweep of ``plant_config(cfg)`` run through the stage cache as
    ``cache_dir/truth_sweep.h5`` (the same stage and key as ``softnav run``'s implicit
    ``truth`` stage). With ``plant.model: rom`` the plant is a
    :class:`softnav.plant.rom_plant.RomPlant` on the reduced model at ``rom_path`` (default:
    the ``truth_rom`` stage run through the same cache as ``cache_dir/truth_rom.h5``),
    solving inside ``tip_pose`` when ``blocking`` (a fake clock), else in its own solver
    process (close it when done). With ``plant.contact`` it is a
    :class:`softnav.plant.contact_plant.ContactPlant`: the plant config's full FEM model
    against the cavity wall (``cavity``), the truth sweep's P-V curve, fake clock only."""
    from softnav.hashing import file_hash
    from softnav.plant.fem_plant import FemPlant
    from softnav.stages.cache import run_cached

    if truth_path is None:
        truth_path = Path(cache_dir) / TruthStage.output
        run_cached(TruthStage(), cfg, {}, truth_path, ctx)
    try:
        plant = FemPlant.from_file(truth_path)
    except InputError:
        raise
    except ValueError as exc:
        raise InputError(f"{truth_path}: cannot build the plant ({exc})") from None
    if plant.n_chambers != cfg.robot.geometry.n_chambers:
        raise InputError(f"{truth_path}: {plant.n_chambers} chambers, config has {cfg.robot.geometry.n_chambers}")
    if cfg.plant.model == "rom":
        return rom_plant(cfg, plant, Path(truth_path), cache_dir, ctx, rom_path, blocking), file_hash(truth_path)
    if cfg.plant.contact:
        return contact_plant(cfg, plant, ctx, blocking), file_hash(truth_path)
    return plant, file_hash(truth_path)


def contact_plant(cfg: Config, table, ctx: RunContext, blocking: bool):
    """The ContactPlant of ``plant.contact``: the plant config's FEM model in contact with
    the wall of ``cfg.cavity``, the P-V curve of the truth sweep's ``table`` plant. Its
    solves block the device, so a real-time run is refused."""
    from softnav.plant.contact_plant import ContactPlant
    from softnav.plant.fem_plant import plant_config
    from softnav.stages.solve import wall_from_config

    if not blocking:
        raise InputError(
            "plant.contact: true: the contact plant solves its full FEM model at every new state, "
            "on a fake clock only (set track.realtime: false)"
        )
    log.info("plant.contact: the simulated robot solves its full FEM model with the cavity wall at every new state")
    try:
        return ContactPlant.from_config(plant_config(cfg), wall_from_config(cfg, ctx.base_dir), table)
    except ValueError as exc:
        raise InputError(f"plant.contact: {exc}") from None


def rom_plant(cfg: Config, table, truth_path: Path, cache_dir: Path, ctx: RunContext, rom_path, blocking: bool):
    """The RomPlant of ``plant.model: rom``: the plant config's reduced model (``rom_path``,
    or the ``truth_rom`` stage on ``truth_path`` through the cache in ``cache_dir``) with the
    P-V curve of the truth sweep's ``table`` plant."""
    from softnav.hashing import file_hash
    from softnav.plant.fem_plant import plant_config
    from softnav.plant.rom_plant import RomPlant
    from softnav.stages.cache import run_cached

    if rom_path is None:
        rom_path = Path(cache_dir) / TruthRomStage.output
        run_cached(TruthRomStage(), cfg, {"truth": truth_path}, rom_path, ctx)
    try:
        rp = RomPlant.from_file(plant_config(cfg), rom_path, table, cfg.plant.rom_tolerance_kpa, blocking)
    except ValueError as exc:
        raise InputError(f"{rom_path}: cannot build the rom plant ({exc})") from None
    rp.source_sha256 = file_hash(rom_path)
    return rp


@dataclass
class SimulatedRobot:
    """The in-process device side: the pump and tracker served on a pty."""

    path: str
    pump: Any
    tracker: Any
    server: Any  # the DeviceServer, or the DirectLink of a fake-clock robot


@contextlib.contextmanager
def simulated_robot(cfg: Config, plant, tick_s: float = 0.002) -> Iterator[SimulatedRobot]:
    """Serve the plant's pump and tracker on a fresh pty; yield a :class:`SimulatedRobot`."""
    from softnav.plant.rig import make_devices
    from softnav.plant.server import frozen_heap, serve_pty

    pump, tracker = make_devices(cfg, plant)
    # the loaded heap frozen before the tick starts (frozen_heap: the largest tick gaps were
    # full garbage collections of it)
    with frozen_heap(), serve_pty([pump, tracker], tick_s=tick_s) as (path, server):
        yield SimulatedRobot(path, pump, tracker, server)


@dataclass(frozen=True)
class LabOptions:
    """The lab's own devices on ``track``, ``probe`` and ``teleop`` (docs/lab.md, docs/slicer.md)."""

    tracker: str | None = option(
        "--tracker",
        help="Tracker address: igtl://HOST:PORT (PLUS, pump-sim --igtl-port), ndi://SERIAL_PORT "
        "(default: the simulated tracker on the device link).",
        default=None,
    )
    publish_igtl: int | None = option(
        "--publish-igtl",
        help="Serve the run over OpenIGTLink on 127.0.0.1:PORT for 3D Slicer (TipToTracker, "
        "TargetToTracker, PointingToTracker, Body).",
        default=None,
    )

    def __post_init__(self) -> None:
        if self.publish_igtl is not None and not 0 < self.publish_igtl < 65536:
            raise InputError(f"--publish-igtl {self.publish_igtl}: expected a TCP port in 1..65535")
        if self.tracker is not None:
            from softnav.plant.trackers import parse_tracker_url

            parse_tracker_url(self.tracker)


def check_lab_options(opts: LabOptions, ctx: RunContext) -> None:
    """``--tracker`` reads the tracker of the robot at ``--port`` (a real rig or pump-sim):
    refused against the in-process simulated robot, whose tracker is its own."""
    if opts.tracker is not None and opts.tracker != "rig" and ctx.port is None:
        raise InputError(
            f"--tracker {opts.tracker}: tracks the robot of --port (a rig or softnav pump-sim); give --port"
        )


def body_sweep(inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> Path | None:
    """The sweep the published body is drawn from: ``--truth``, else the simulated robot's
    cached truth sweep (no ``--port``); None for a robot of its own (the arc body)."""
    truth = inputs.get("truth")
    if truth:
        return Path(truth)
    return Path(output).parent / TruthStage.output if ctx.port is None else None


def open_publisher(cfg: Config, opts: LabOptions, stack: contextlib.ExitStack, sweep: Path | None):
    """The :class:`softnav.view.igtl_publish.IgtlPublisher` of ``--publish-igtl`` (closed by
    ``stack``), drawing the body from ``sweep``'s displacements (else the arc body); None
    without the flag."""
    if opts.publish_igtl is None:
        return None
    from softnav.stages.view import load_body
    from softnav.view.igtl_publish import IgtlPublisher

    body = load_body(cfg, sweep if sweep is not None and Path(sweep).is_file() else None)
    return stack.enter_context(IgtlPublisher(opts.publish_igtl, body))


class TrackStage(Stage):
    """Closed-loop tracking of the reference path against the (simulated) robot."""

    name = "track"
    output = "track.h5"
    sections: ClassVar[tuple[str, ...]] = ("robot", "cavity", "controller", "trajectory", "plant", "track")
    inputs = ("lookup", "truth")

    command_help = """Closed-loop figure-eight tracking against the simulated robot over the pump protocol.

    Exit codes: 0 completed; 1 stopped by the device or the link (fault, reset, dead link);
    2 bad input or a busy device; 3 stopped on a bad tracker reading (stale, jump, NaN,
    frozen, clock jump, away from the model) or a lasting tracking error;
    130 Ctrl-C. Every stop vents the pump and keeps the log (``*.aborted.h5``)."""
    config_help = "Config YAML (trajectory, controller, plant, track)."
    input_flags = flags(
        lookup=Flag(("--lookup",), "lookup.h5 of the controller's model.", ...),
        truth=Flag(
            ("--truth",),
            "Truth sweep of the simulated robot (default: computed for the plant config, cached beside -o).",
        ),
        rom=Flag(
            ("--rom",), "rom.h5 of the controller's model (`softnav rom`): needed by controller.jacobian: online."
        ),
        truth_rom=Flag(
            ("--truth-rom",),
            "rom.h5 of the simulated robot with plant.model: rom (default: built from its truth sweep, beside -o).",
        ),
    )
    output_flag = Flag(("-o", "--output"), "Output track.h5.", ...)
    Options = LabOptions
    context_flags = flags(
        port=Flag(("--port",), "Serial port / URL of the robot (default: simulate on a pty)."),
        trajectory=Flag(("--trajectory",), "CSV x,y,z (mm) replacing the configured path."),
        progress=Flag(("--progress/--no-progress",), "Show a progress bar.", True),
        reset_fault=Flag(
            ("--reset-fault",), "Clear this latched pump fault (e.g. WATCHDOG) before arming; never done automatically."
        ),
        open_loop=Flag(
            ("--open-loop",), "Feedforward: command the model's inverse, no tracker feedback (docs/probe.md).", False
        ),
    )

    def lab_devices(self, cfg: Config, inputs, output: Path, ctx: RunContext, stack) -> tuple:
        """(options, publisher or None): ``--tracker`` checked, ``--publish-igtl``'s server opened."""
        opts: LabOptions = self.options_in(ctx)
        check_lab_options(opts, ctx)
        return opts, open_publisher(cfg, opts, stack, body_sweep(inputs, output, ctx))

    def inputs_for(self, cfg: Config) -> tuple[str, ...]:
        """``lookup`` and ``truth``, plus ``truth_rom`` (``plant.model: rom``) and ``rom``
        (``controller.jacobian: online``)."""
        return self.inputs + model_inputs(cfg)

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``cavity.mesh_file`` of a mesh cavity and ``trajectory.csv_file`` of a CSV path."""
        return config_files(cfg, ("cavity.mesh_file", "trajectory.csv_file"), base_dir)

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> TrackSummary:
        """Follow the reference path with the controller on ``inputs["lookup"]`` against the
        robot of ``ctx.port``, else the simulated one (the truth sweep ``inputs["truth"]``, or
        computed through the cache beside ``output``; on a pty with ``track.realtime``, else on
        a fake clock), and write track.h5.

        Raises
        ------
        TrackAborted
            The run stopped before the end other than by Ctrl-C; the pump is vented and the
            log written to ``track.aborted.h5``.
        InputError
            A cavity that does not hold the robot, a trajectory of fewer than two points, a
            table without the sensitivities ``--open-loop`` or the complementary pose filter need.
        """
        from softnav.control.controller import Controller, controller_params
        from softnav.geometry.cavity import cavity_from_config
        from softnav.hashing import file_hash
        from softnav.lookup.targets import load_table
        from softnav.plant.server import frozen_heap
        from softnav.stages.lookup import check_holds_robot

        output = Path(output)
        lookup_path = need(inputs, "lookup", self.name)
        cavity = cavity_from_config(cfg.cavity, ctx.base_dir)
        check_holds_robot(cfg, cavity)
        table = load_table(lookup_path, cavity)
        ref = reference_path(cfg, cavity, ctx.trajectory, ctx.base_dir)
        n_steps = len(ref) - 1 if cfg.track.max_steps is None else min(len(ref) - 1, cfg.track.max_steps)
        if n_steps < 1:
            raise InputError("trajectory: needs at least two points")
        controller = Controller(table, cavity, controller_params(cfg))
        _ready_table(cfg, ctx, table, lookup_path)
        unreachable = _count_unreachable(ref, table)
        truth_sha = ""
        with contextlib.ExitStack() as stack:
            robot, fake = None, None
            plant = None
            # before the simulated robot starts ticking: the fem_async process's start and the
            # online model's first (cold) solve must not hold up the device
            parts = live_jacobian(cfg, controller, inputs, stack, cfg.track.realtime or ctx.port is not None)
            if ctx.port is None:
                truth, trom = inputs.get("truth"), inputs.get("truth_rom")
                plant, truth_sha = truth_plant(
                    cfg,
                    Path(truth) if truth else None,
                    output.parent,
                    ctx,
                    Path(trom) if trom else None,
                    blocking=not cfg.track.realtime,
                )
                if hasattr(plant, "close"):
                    stack.callback(plant.close)
            if cfg.track.realtime or ctx.port is not None:
                # everything is loaded: no full collection of that heap inside the run (and
                # none while the simulated device ticks)
                stack.enter_context(frozen_heap())
            url = ctx.port
            if url is None:
                if cfg.track.realtime:
                    robot = stack.enter_context(simulated_robot(cfg, plant))
                else:  # the same firmware and clients on a fake clock (softnav.plant.direct)
                    robot, fake = fake_clock_robot(cfg, plant)
                url = robot.path
            link_name = ctx.port if ctx.port is not None else f"simulated {'pty ' if fake is None else ''}{url}"
            attrs = {
                "config_sha256": self.config_sha256(cfg),
                "lookup_sha256": file_hash(lookup_path),
                "truth_sha256": truth_sha,
                "link": link_name,
                "unreachable_points": unreachable,
                "open_loop": bool(ctx.open_loop),
            }
            if cfg.controller.jacobian == "online":
                attrs["rom_sha256"] = file_hash(inputs["rom"]) if "rom" in inputs else ""
            truth_rom_sha = getattr(plant, "source_sha256", None)
            if truth_rom_sha:
                attrs["truth_rom_sha256"] = truth_rom_sha
            extra = run_statistics(parts, plant, robot)
            summary = _run_on_link(
                cfg, controller, cavity, ref, n_steps, url, robot, ctx, output, attrs, fake, extra,
                *self.lab_devices(cfg, inputs, output, ctx, stack),
            )  # fmt: skip
        summary = replace(summary, unreachable_points=unreachable)
        if summary.status not in ("completed", "interrupted"):
            raise TrackAborted(
                f"track stopped ({summary.status}): {summary.message}; "
                f"log of {summary.steps} steps in {summary.output}",
                summary,
            )
        return summary


def _ready_table(cfg: Config, ctx: RunContext, table, lookup_path: Path) -> None:
    """Refuse a table without the sensitivities the run needs (``--open-loop``, the
    complementary pose filter), and do the loop's first-time work now, not inside its first
    real-time step: the table's lazy indexes and the import of osqp."""
    if ctx.open_loop and not table.has_sensitivities:
        raise InputError(f"{lookup_path}: --open-loop needs the table's sensitivities (dpos_du, daxis_du)")
    if cfg.track.pose_filter == "complementary" and cfg.track.pose_filter_gain < 1 and not table.has_sensitivities:
        raise InputError(
            f"{lookup_path}: track.pose_filter = complementary needs the table's sensitivities "
            "(dpos_du, daxis_du); set track.pose_filter: none"
        )
    if cfg.controller.load_estimation and not table.has_compliance:
        raise InputError(
            f"{lookup_path}: controller.load_estimation needs the table's tip compliance (dpos_df, daxis_df): "
            "a sweep made by this softnav"
        )
    _ = (table.target_tree, table.pressure_tree, table.target_bounds, table.coarse_targets)
    import osqp  # noqa: F401  (first import ~30 ms, kept out of the loop)


def _count_unreachable(ref: np.ndarray, table) -> int:
    """The points of ``ref`` outside the table's sampled workspace, with a warning if any."""
    from softnav.control.loop import unreachable_points

    unreachable = unreachable_points(ref, table)
    if unreachable:
        log.warning(
            "trajectory: %d of %d points lie outside the sampled workspace (farther from every "
            "sample's targeting point than 3 sample spacings)",
            unreachable,
            len(ref),
        )
    return unreachable


def model_inputs(cfg: Config) -> tuple[str, ...]:
    """The reduced models a run of ``cfg`` against the simulated robot reads: ``truth_rom``
    (``plant.model: rom``) and ``rom`` (``controller.jacobian: online``)."""
    return (("truth_rom",) if cfg.plant.model == "rom" else ()) + (
        ("rom",) if cfg.controller.jacobian == "online" else ()
    )


def live_jacobian(cfg: Config, controller, inputs: Mapping[str, Path], stack, realtime: bool = False) -> list:
    """Wire the live Jacobian of ``controller.jacobian`` into ``controller`` (fem_async: the
    background full FEM; online: the controller's reduced model, rom.h5 of the ``rom``
    stage; ``realtime``: solved in a process of its own with the deadline
    ``controller.online_budget_s`` per step); returns the callables giving its track.h5 attributes
    (``fem_async_*``, ``online_*``) after the run."""
    parts: list = []
    if cfg.controller.jacobian == "fem_async":
        from softnav.control.async_fem import AsyncFemSensitivities

        fem = stack.enter_context(AsyncFemSensitivities(cfg))
        fem.prime(np.zeros(cfg.robot.geometry.n_chambers))  # the vented robot, before the device ticks
        controller.sensitivities = fem
        parts.append(lambda: {f"fem_async_{k}": v for k, v in fem.stats().items()})
    if cfg.controller.jacobian == "online":
        from softnav.control.online import OnlineRomSensitivities
        from softnav.stages.rom import load_rom

        if "rom" not in inputs:
            raise InputError(
                "controller.jacobian = 'online': needs the controller's reduced model (softnav rom CONFIG "
                "--sweep SWEEP -o rom.h5, then --rom rom.h5; softnav run builds it)"
            )
        budget = cfg.controller.online_budget_s
        if budget is None:
            budget = 0.5 / cfg.track.rate_hz
        online: Any
        if realtime:  # in a process of its own, with a deadline
            from softnav.control.online import BudgetedRomSensitivities

            rom_cfg = Config.model_validate(cfg.model_dump()).model_dump_json()
            online = stack.enter_context(BudgetedRomSensitivities(rom_cfg, str(inputs["rom"]), budget))
        else:  # the fake clock: no deadline to keep, the solve at every step's own pressures
            rom, _, _ = load_rom(cfg, Path(inputs["rom"]))
            online = OnlineRomSensitivities(rom, cfg.solver)
        controller.sensitivities = online
        parts.append(lambda: {f"online_{k}": v for k, v in online.stats().items()})
    return parts


def run_statistics(parts: list, plant, robot):
    """``extra() -> dict``: the track.h5 attributes measured over the run: the live
    Jacobian's (``parts``), the rom plant's (``plant_rom_*``) and the real-time simulated
    robot's tick statistics (``device_*``); None when there are none."""
    parts = list(parts)
    if plant is not None and hasattr(plant, "stats"):
        prefix = getattr(plant, "stats_prefix", "plant_rom_")
        parts.append(lambda: {f"{prefix}{k}": v for k, v in plant.stats().items()})
    server = getattr(robot, "server", None)
    if server is not None and hasattr(server, "tick_s"):  # the real-time simulated robot
        parts.append(
            lambda: {
                "device_tick_s": server.tick_s,
                "device_ticks": server.stats.ticks,
                "device_max_tick_gap_s": server.stats.max_tick_gap_s,
            }
        )
    if not parts:
        return None
    return lambda: {k: v for part in parts for k, v in part().items()}


def fake_clock_robot(cfg: Config, plant):
    """(:class:`SimulatedRobot` on a DirectLink, its FakeClock): the rig's pump and tracker
    on a fake clock, reached through the real clients without a pty or real time."""
    from softnav.plant.direct import DirectLink, FakeClock
    from softnav.plant.rig import make_devices

    fake = FakeClock()
    pump, tracker = make_devices(cfg, plant, clock=fake)
    fake.devices = [pump, tracker]
    return SimulatedRobot("fake clock", pump, tracker, DirectLink([pump, tracker])), fake


def _run_on_link(
    cfg: Config,
    controller,
    cavity,
    ref,
    n_steps: int,
    url: str,
    robot,
    ctx: RunContext,
    output: Path,
    attrs: dict,
    fake=None,
    extra=None,
    opts: LabOptions | None = None,
    publisher=None,
) -> TrackSummary:
    """The loop on the link at ``url``; ``extra()`` (optional) adds attributes to track.h5
    after the run (the fem_async Jacobian's update statistics); the tracker of
    ``opts.tracker`` (default the device link's) and ``publisher`` (``--publish-igtl``)."""
    from softnav.control.loop import ClosedLoop, TrackLog, device_events, run_steps, summarise
    from softnav.io import schema
    from softnav.plant.clients import PumpClient
    from softnav.plant.link import open_link
    from softnav.plant.trackers import open_tracker

    t_start = time.monotonic()
    log_ = TrackLog(cfg.robot.geometry.n_chambers)
    tr = cfg.track
    with open_link(url) if fake is None else contextlib.nullcontext(robot.server) as link:
        pump = PumpClient(link, tr.retries, tr.timeout_s, u_max_kpa=pressure_ceiling_kpa(cfg))
        tracker = open_tracker(cfg, opts.tracker if opts else None, link, time.monotonic if fake is None else fake)
        feedback = precompensate = None
        if ctx.open_loop:
            from softnav.control.openloop import InversePlay, ModelPose

            feedback = ModelPose(controller.table)
            if cfg.calibrate.hysteresis_kpa > 0:  # the calibrated play band, inverted
                precompensate = InversePlay(cfg.robot.geometry.n_chambers, cfg.calibrate.hysteresis_kpa)
        clock = {} if fake is None else {"clock": fake, "sleep": fake.sleep}
        loop = ClosedLoop(
            cfg,
            controller,
            cavity,
            ref,
            pump,
            tracker,
            robot,
            log_,
            reset_fault=ctx.reset_fault,
            feedback=feedback,
            precompensate=precompensate,
            publisher=publisher,
            **clock,
        )
        try:
            status, message = run_steps(loop, n_steps, bool(ctx.progress))
        finally:
            loop.vent()
            end_sessions(pump, tracker)
    if status != "completed":  # "pump vented" only after an acknowledged VENT (or BYE)
        message = f"{message}; {pump.vent_report()}"
    log_.event(loop.clock() - loop.t0, "stop", f"{status}: {message}")
    if status != "completed":
        log.warning("track %s: %s", status, message)
    data = schema.TrackData(
        steps=log_.steps(),
        events=device_events(log_, robot, loop.t0),
        attrs={
            **attrs,
            **(extra() if extra is not None else {}),
            **{f"monitor_{k}": v for k, v in loop.monitor.margins().items()},
            **loop.clock_stats(),
            **(publisher.finish() if publisher is not None else {}),
            "status": status,
            "message": message,
            "rate_hz": tr.rate_hz,
            "u_max_kpa": cfg.robot.u_max_kpa,
            "n_chambers": cfg.robot.geometry.n_chambers,
            "trajectory_points": len(ref),
        },
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    if status != "completed":
        # an aborted run keeps its log (the events say why) but never replaces a result
        output = output.with_name(output.stem + ".aborted" + output.suffix)
    schema.write_track(output, data)
    s = summarise(data, status, message, output, time.monotonic() - t_start)
    return TrackSummary(output=output, name=cfg.name, **{k: v for k, v in s.items() if k != "output"})


def end_sessions(pump, tracker) -> None:
    """BYE to both devices, so that the next host need not wait out their watchdogs (the
    pump has vented already); a dead link is left to the watchdogs."""
    from softnav.plant.clients import DeviceError

    for client in (pump, tracker):
        try:
            client.close()
        except DeviceError as exc:
            log.info("closing the %s session: %s", type(client).__name__, exc)
