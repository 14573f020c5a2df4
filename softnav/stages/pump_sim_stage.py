"""Stage ``pump-sim``: serve the simulated pump and tracker until stopped.

The devices (:func:`softnav.plant.fem_plant.make_devices`) run on the FEM plant of a
truth sweep (``--truth``, or computed for ``plant_config(cfg)`` like the track stage)
and tick in real time. They answer on a fresh pseudo-terminal, whose slave path is
handed to ``on_ready`` (the CLI prints it), or on a given serial port / pyserial URL.
A host connects with ``softnav track CONFIG --lookup ... --port PATH`` or any client
of docs/protocol.md.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Callable

from softnav.config import Config

log = logging.getLogger(__name__)

__all__ = ["run"]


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


def run(cfg: Config, truth_path: str | Path | None = None, port: str | None = None,
        on_ready: Callable[[str], None] | None = None, stop: threading.Event | None = None,
        cache_dir: str | Path = ".", tick_s: float = 0.002) -> dict:
    """Serve until Ctrl-C (or ``stop`` is set); return counters of the run.

    Parameters
    ----------
    cfg : Config
    truth_path : path, optional
        Truth sweep; default computed for ``plant_config(cfg)`` into ``cache_dir``.
    port : str, optional
        Serve this port instead of a new pty.
    on_ready : callable, optional
        Called with the device path once serving.
    stop : threading.Event, optional
        Set it to stop serving (tests); Ctrl-C and, from the main thread, SIGTERM stop as well.
    cache_dir : path
    tick_s : float
        Device tick period.

    Returns
    -------
    dict
        ``path``, ``seconds``, ``frames``, ``replies``, ``ticks``, ``max_tick_gap_s``,
        ``pump_events``, ``tracker_events``, ``truth_sha256``.
    """
    from softnav.plant.fem_plant import make_devices
    from softnav.plant.server import serve_port, serve_pty
    from softnav.stages.track_stage import truth_plant

    plant, truth_sha = truth_plant(cfg, truth_path, cache_dir)
    pump, tracker = make_devices(cfg, plant)
    stop = stop if stop is not None else threading.Event()
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        stack.enter_context(_stop_on_sigterm(stop))
        if port is None:
            path, server = stack.enter_context(serve_pty([pump, tracker], tick_s=tick_s))
        else:
            path, server = port, stack.enter_context(serve_port(port, [pump, tracker], tick_s=tick_s))
        log.info("pump-sim serving on %s", path)
        if on_ready is not None:
            on_ready(path)
        try:
            while not stop.wait(0.1) and server.running:
                pass
        except KeyboardInterrupt:
            log.info("pump-sim: interrupted")
    s = server.stats
    return {"path": path, "seconds": time.monotonic() - t0, "frames": s.frames, "replies": s.replies,
            "ticks": s.ticks, "max_tick_gap_s": s.max_tick_gap_s, "pump_events": len(pump.events()),
            "tracker_events": len(tracker.events()), "truth_sha256": truth_sha}
