"""Command ``pump-sim`` (a service, not a pipeline stage): serve the simulated pump and tracker until stopped.

The devices (:func:`softnav.plant.rig.make_devices`) run on the FEM plant of a
truth sweep (``--truth``, or computed for ``plant_config(cfg)`` like the track stage)
and tick in real time. They answer on a fresh pseudo-terminal, whose slave path is
handed to ``on_ready`` (the CLI prints it), or on a given serial port / pyserial URL.
A host connects with ``softnav track CONFIG --lookup ... --port PATH`` or any client
of docs/protocol.md. With ``--igtl-port A`` the simulated tracker is also served as PLUS
Server serves a real one (:class:`softnav.plant.igtl.PlusStream`: TRANSFORM
``tracker.device_name`` streamed on 127.0.0.1:A), for ``--tracker igtl://127.0.0.1:A``.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from softnav.config import Config
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags, option

log = logging.getLogger(__name__)

__all__ = ["PumpSimOptions", "PumpSimStage", "PumpSimSummary", "serve"]


@contextlib.contextmanager
def _stop_on_sigterm(stop: threading.Event):
    """While serving from the main thread, SIGTERM sets ``stop`` (a clean exit, like Ctrl-C)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass(frozen=True)
class PumpSimSummary(Summary):
    """Counters of a pump-sim run (``output`` None: it writes no file); serving until
    stopped (Ctrl-C, SIGTERM) is its completion."""

    path: str
    seconds: float
    frames: int
    replies: int
    ticks: int
    max_tick_gap_s: float
    pump_events: int
    tracker_events: int
    truth_sha256: str
    igtl_sent: int = 0

    def line(self) -> str:
        """The serving time, the frames and replies exchanged, the device ticks and the
        largest gap between two ticks."""
        return (
            f"stopped after {self.seconds:.1f} s: {self.frames} frames, {self.replies} replies, "
            f"{self.ticks} ticks, largest tick gap {self.max_tick_gap_s * 1e3:.1f} ms"
        )


def serve(
    cfg: Config,
    truth_path: str | Path | None = None,
    ctx: RunContext = RunContext(),
    on_ready: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
    cache_dir: str | Path = ".",
    tick_s: float = 0.002,
    igtl_port: int | None = None,
) -> PumpSimSummary:
    """Serve until Ctrl-C (or ``stop`` is set); return counters of the run.

    Parameters
    ----------
    cfg : Config
    truth_path : path, optional
        Truth sweep; default computed for ``plant_config(cfg)`` into ``cache_dir``.
    ctx : RunContext
        ``ctx.port``: serve this port instead of a new pty.
    on_ready : callable, optional
        Called with the device path once serving.
    stop : threading.Event, optional
        Set it to stop serving (tests); Ctrl-C and, from the main thread, SIGTERM stop as well.
    cache_dir : path
    tick_s : float
        Device tick period.
    igtl_port : int, optional
        Also stream the tracker over OpenIGTLink on 127.0.0.1 at this port (PLUS-style).

    Returns
    -------
    PumpSimSummary
    """
    from softnav.plant.rig import make_devices
    from softnav.plant.server import frozen_heap, serve_port, serve_pty
    from softnav.stages.track import truth_plant

    port = ctx.port
    plant, truth_sha = truth_plant(cfg, Path(truth_path) if truth_path else None, Path(cache_dir), ctx)
    pump, tracker = make_devices(cfg, plant)
    stop = stop if stop is not None else threading.Event()
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        if hasattr(plant, "close"):  # the rom plant's solver process
            stack.callback(plant.close)
        stack.enter_context(_stop_on_sigterm(stop))
        stack.enter_context(frozen_heap())  # the plant loaded: no full collection of it while ticking
        if port is None:
            path, server = stack.enter_context(serve_pty([pump, tracker], tick_s=tick_s))
        else:
            path, server = port, stack.enter_context(serve_port(port, [pump, tracker], tick_s=tick_s))
        stream = None
        if igtl_port is not None:
            from softnav.plant.igtl import PlusStream

            stream = stack.enter_context(PlusStream(tracker.measure, igtl_port, cfg.tracker.device_name))
            log.info("pump-sim streaming TRANSFORM %s on igtl://127.0.0.1:%d", cfg.tracker.device_name, stream.port)
        log.info("pump-sim serving on %s", path)
        if on_ready is not None:
            on_ready(path)
        try:
            while not stop.wait(0.1) and server.running:
                pass
        except KeyboardInterrupt:
            log.info("pump-sim: interrupted")
    s = server.stats
    return PumpSimSummary(
        output=None,
        path=path,
        seconds=time.monotonic() - t0,
        frames=s.frames,
        replies=s.replies,
        ticks=s.ticks,
        max_tick_gap_s=s.max_tick_gap_s,
        pump_events=len(pump.events()),
        tracker_events=len(tracker.events()),
        truth_sha256=truth_sha,
        igtl_sent=stream.sent if stream is not None else 0,
    )


@dataclass(frozen=True)
class PumpSimOptions:
    """The options of ``softnav pump-sim``."""

    igtl_port: int | None = option(
        "--igtl-port",
        help="Also serve the simulated tracker over OpenIGTLink on 127.0.0.1:PORT, as PLUS Server would.",
        default=None,
    )

    def __post_init__(self) -> None:
        if self.igtl_port is not None and not 0 < self.igtl_port < 65536:
            from softnav.errors import InputError

            raise InputError(f"--igtl-port {self.igtl_port}: expected a TCP port in 1..65535")


class PumpSimStage(Stage):
    """The simulated robot as a service (a command, not a pipeline stage: it writes nothing)."""

    name = "pump_sim"
    output = ""
    sections = ("robot", "solver", "sweep", "plant")
    command_help = "Serve the simulated pump and tracker on a pseudo-terminal (prints its path) or a port."
    config_help = "Config YAML (robot, plant)."
    input_flags = flags(truth=Flag(("--truth",), "Truth sweep (default: computed, cached here)."))
    output_flag = None
    Options = PumpSimOptions
    context_flags = flags(port=Flag(("--port",), "Serve this port instead of a new pty."))
    summary_on_stderr = True

    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path | None, ctx: RunContext) -> PumpSimSummary:
        """Serve until Ctrl-C or SIGTERM; ``ctx.on_ready`` gets the device path."""
        opts: PumpSimOptions = self.options_in(ctx)
        return serve(cfg, inputs.get("truth"), ctx, on_ready=ctx.on_ready, igtl_port=opts.igtl_port)
