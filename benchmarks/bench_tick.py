"""The simulated device's largest tick gap: under floods on the line, and in a real-time track.

**Floods** (the default):

    python benchmarks/bench_tick.py [--runs 3] [--json results/reference/benchmarks/tick_flood.json]

A pump (``PumpDevice`` on a ``LinearPlant``, 2 ms tick, sensor checks on) is served on a pty
while another process floods the line: 1 MB of random bytes ("junk"), or 50,000 well-formed
frames the pump refuses (HEARTBEATs with random session ids and tags: ERROR 6 each,
"refused"); the flooder drains the replies. Three servers, alternating in each run:

* ``own_process``: the pump's tick in a process of its own (``softnav.plant.tick_process``,
  ``softnav.plant.server.DeviceServer`` as it is); the gaps are the tick process's;
* ``own_thread``: the tick on a thread of the server's process (``DeviceServer(...,
  tick_process=False)``), the interpreter's switch interval at a quarter tick;
* ``inline`` (the baseline): the ticks run in the communications thread between reads, as
  the server did before the tick thread (a busy line delays the trip).

Printed per run and variant: the largest tick gap and the 99.9th percentile (over every tick
from the flood's first byte to its last reply), the ticks later than two periods, the longest
garbage collection of the server's process meanwhile, and the flood's duration. The last line
is one JSON object (also written to ``--json``): per flood and variant the largest gap and the
largest 99.9th percentile over the runs, and the ratios inline / own_process
(``ratio_inline``, ``ratio_inline_p999``) and own_thread / own_process (``ratio_thread``).

**Cause** (``--diagnose``): the tick thread's gaps with the suspects switched off one at a
time, per flood: ``own_thread`` as above, ``own_thread_nogc`` (the garbage collector of the
server's process disabled during the flood) and, beside the latter through the whole flood,
``bare_process``: a process that only sleeps to a 2 ms deadline at the tick process's
priority (what the OS alone allows the tick process).

**Track** (``--track``): the largest tick gap of a real-time track, with the loaded heap
frozen (``softnav.plant.server.frozen_heap``, what every real-time run does) against the same
run with the freeze switched off, alternating, each run in a fresh process (as ``softnav
track`` runs: whether a full collection falls inside the run depends on the process's
history).

    python benchmarks/bench_tick.py --track [--dir RESULTS] [--config CONFIG] [--runs 2]

``RESULTS`` is a ``softnav run`` results folder of ``CONFIG`` holding lookup.h5 and
truth_sweep.h5, and with ``plant.model: rom`` / ``controller.jacobian: online`` also
truth_rom.h5 / rom.h5 (the paper figures in the README: the paper config with
``plant.model: rom``, ``controller.jacobian: online``, whose builds
take ~45 min of both cores). ``--track`` without ``--dir``: configs/ci.yaml, whose results
folder is made first (``softnav run pipelines/ci_scaled.yaml`` builds it in
results/ci_scaled, ~20 s).
Each run is the track stage at the config's own settings (real time, 2 ms tick); the figure
is ``device_max_tick_gap_s`` of its track.h5. The last line is one JSON object:
gap_frozen_ms, gap_unfrozen_ms (max over the runs), their per-run lists and the ratio
unfrozen / frozen.

Other load on the machine widens every gap but the tick process's (run the floods a few times:
the spread of the runs is in the JSON).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TICK_S = 0.002
JUNK_BYTES = 1 << 20
REFUSED_FRAMES = 50_000
VARIANTS = ("inline", "own_thread", "own_process")
DIAGNOSE = ("own_thread", "own_thread_nogc")


# ------------------------------------------------------------------------- floods
def flood_bytes(kind: str) -> bytes:
    """The flood: 1 MB of random bytes, or 50k HEARTBEATs the pump refuses (random session, tag)."""
    from softnav.plant import protocol as P

    rng = np.random.default_rng(7)
    if kind == "junk":
        return rng.bytes(JUNK_BYTES)
    sessions = rng.integers(1, 0x10000, REFUSED_FRAMES)
    frames = []
    for i, session in enumerate(sessions):
        frame = P.Frame(P.PUMP_ADDRESS, i + 1, P.MsgId.HEARTBEAT, b"", int(session), rng.bytes(P.TAG_SIZE))
        frames.append(P.encode_frame(frame))
    return b"".join(frames)


def flood_child(kind: str, path: str) -> None:
    """Write the flood to the pty slave ``path`` (blocking writes), draining the replies."""
    data = flood_bytes(kind)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    done = threading.Event()

    def drain() -> None:
        os.set_blocking(fd, False)
        while not done.is_set():
            try:
                os.read(fd, 65536)
            except BlockingIOError:
                time.sleep(0.0005)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    view, sent = memoryview(data), 0
    while sent < len(view):
        try:
            sent += os.write(fd, view[sent : sent + 4096])
        except BlockingIOError:
            time.sleep(0.0002)
    time.sleep(0.2)  # the device's last replies
    done.set()
    os.close(fd)


def _server_class(variant: str):
    """The server under test, recording every tick gap of its tick thread; ``inline``: the old
    loop (ticks in the communications thread)."""
    from softnav.plant import server as S

    class Recording(S.DeviceServer):
        gaps: list[float]

        def _tick_all(self, dt: float) -> None:
            super()._tick_all(dt)
            self.gaps.append(dt)

        def start(self):
            self.gaps = []
            return super().start()

    class Inline(Recording):
        def _run_ticks(self) -> None:  # no tick thread: the ticks come from the loop below
            return

        def _run(self) -> None:
            last_tick = last_byte = self._clock()
            while not self._stop.is_set():
                last_byte = self._receive(last_byte)
                now = self._clock()
                if now - last_tick >= self.tick_s:
                    self._tick_all(now - last_tick)
                    last_tick = now

    return Inline if variant == "inline" else Recording


@contextlib.contextmanager
def _gc_pauses(pauses: list[float]):
    """Record the duration (ms) of every garbage collection of this process meanwhile."""
    started: list[float] = []

    def callback(phase: str, _info: dict) -> None:
        if phase == "start":
            started.append(time.perf_counter())
        elif started:
            pauses.append((time.perf_counter() - started.pop()) * 1e3)

    gc.callbacks.append(callback)
    try:
        yield
    finally:
        gc.callbacks.remove(callback)


def bare_ticker() -> None:
    """A process that only sleeps to a 2 ms deadline at the tick process's priority, until
    SIGTERM; prints its gaps' largest and 99.9th percentile."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(2))  # the tick process's
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    last = time.monotonic()
    deadline, gaps = last + TICK_S, []
    while not stop:
        time.sleep(max(0.0, deadline - time.monotonic()))
        now = time.monotonic()
        gaps.append(now - last)
        last, deadline = now, max(deadline + TICK_S, now)
    g = np.array(gaps) * 1e3
    print(json.dumps({"max_ms": float(g.max()), "p999_ms": float(np.percentile(g, 99.9))}))


def flood_once(kind: str, variant: str) -> dict[str, float]:
    """Serve a pump on a pty, flood it from another process; the tick gaps while it lasts."""
    from softnav.config import Config
    from softnav.plant.link import PtyPair
    from softnav.plant.params import pump_params
    from softnav.plant.pump import PumpDevice
    from softnav.plant.robot import LinearPlant

    pump = PumpDevice(3, 55.0, LinearPlant(), pump_params(Config.model_construct()))
    pauses: list[float] = []
    bare = None
    with PtyPair() as pty:
        process = variant == "own_process"
        server = _server_class(variant)(pump, pty.master_link(), tick_s=TICK_S, tick_process=process)
        with server:
            time.sleep(0.3)  # settle
            if variant == "own_thread_nogc":
                gc.disable()
                cmd = [sys.executable, __file__, "--bare-ticker"]
                bare = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
                time.sleep(0.5)  # its imports done: it ticks through the whole flood
            child = subprocess.Popen([sys.executable, __file__, "--flood-child", kind, pty.slave_path])
            shared = pump.tick_process
            start = shared.ticks if process else len(server.gaps)
            t0 = time.monotonic()
            with _gc_pauses(pauses):
                child.wait(timeout=600)
            duration = time.monotonic() - t0
            gc.enable()
            gaps = (shared.gaps_since(start) if process else np.array(server.gaps[start:])) * 1e3
            frames = server.stats.frames
    out = {
        "max_ms": float(gaps.max()),
        "p999_ms": float(np.percentile(gaps, 99.9)),
        "late_ticks": int(np.sum(gaps > 2 * TICK_S * 1e3)),
        "ticks": int(gaps.size),
        "gc_max_ms": max(pauses, default=0.0),
        "duration_s": duration,
        "frames": frames,
    }
    if bare is not None:
        bare.terminate()
        ticker = json.loads(bare.communicate(timeout=60)[0])
        out.update(bare_max_ms=ticker["max_ms"], bare_p999_ms=ticker["p999_ms"])
    return out


def _print_run(i: int, kind: str, variant: str, r: dict[str, float]) -> None:
    bare = f"; bare_process {r['bare_max_ms']:.2f} ms" if "bare_max_ms" in r else ""
    print(
        f"run {i + 1} {kind:>7} {variant:>15}: largest tick gap {r['max_ms']:6.2f} ms, "
        f"99.9 % {r['p999_ms']:5.2f} ms, {r['late_ticks']:4d} of {r['ticks']} ticks > 2 periods, "
        f"longest GC {r['gc_max_ms']:5.1f} ms, flood {r['duration_s']:.2f} s ({r['frames']} frames, "
        f"load {os.getloadavg()[0]:.2f}){bare}",
        flush=True,
    )


def run_diagnose(runs: int) -> None:
    worst: dict[str, float] = {}
    for i in range(runs):
        for kind in ("junk", "refused"):
            for variant in DIAGNOSE:
                r = flood_once(kind, variant)
                _print_run(i, kind, variant, r)
                for key in ("max_ms", "gc_max_ms", "bare_max_ms"):
                    if key in r:
                        name = f"{kind}_{variant}_{key}"
                        worst[name] = max(worst.get(name, 0.0), r[key])
    print(json.dumps(worst))


def run_floods(runs: int, json_path: Path | None) -> None:
    results: dict[str, dict[str, list[dict[str, float]]]] = {k: {v: [] for v in VARIANTS} for k in ("junk", "refused")}
    for i in range(runs):
        for kind in results:
            for variant in VARIANTS:
                r = flood_once(kind, variant)
                results[kind][variant].append(r)
                _print_run(i, kind, variant, r)
    summary: dict[str, object] = {"tick_ms": TICK_S * 1e3, "junk_bytes": JUNK_BYTES, "refused_frames": REFUSED_FRAMES}
    for kind, by_variant in results.items():
        worst = {v: max(r["max_ms"] for r in rs) for v, rs in by_variant.items()}
        p999 = {v: max(r["p999_ms"] for r in rs) for v, rs in by_variant.items()}
        summary[kind] = {
            **{f"gap_{v}_ms": worst[v] for v in VARIANTS},
            **{f"p999_{v}_ms": p999[v] for v in VARIANTS},
            "ratio_inline": worst["inline"] / worst["own_process"],
            "ratio_inline_p999": p999["inline"] / p999["own_process"],
            "ratio_thread": worst["own_thread"] / worst["own_process"],
            "runs": by_variant,
        }
    summary["python"] = sys.version.split()[0]
    summary["cpus"] = os.cpu_count()
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(summary, indent=1) + "\n")
    print(
        json.dumps(
            {
                k: {kk: vv for kk, vv in v.items() if kk != "runs"} if isinstance(v, dict) else v
                for k, v in summary.items()
            }
        )
    )


# -------------------------------------------------------------------------- track


def track_once(cfg_path: Path, folder: Path, out: Path) -> None:
    """One track run of the config on the folder's files (in this process)."""
    from softnav.config import load_config
    from softnav.stages import TRACK
    from softnav.stages.base import RunContext

    cfg = load_config(cfg_path)
    inputs = {"lookup": folder / "lookup.h5", "truth": folder / "truth_sweep.h5"}
    if cfg.plant.model == "rom":
        inputs["truth_rom"] = folder / "truth_rom.h5"
    if cfg.controller.jacobian == "online":
        inputs["rom"] = folder / "rom.h5"
    for name, path in inputs.items():
        if not path.exists():
            raise SystemExit(f"{path}: missing ({name}); run the config's pipeline into {folder} first")
    TRACK.run(cfg, inputs, out, RunContext())


def child(variant: str, cfg_path: Path, folder: Path, out: Path) -> None:
    import softnav.plant.server as server

    if variant == "unfrozen":  # the switch-off: every frozen_heap() a no-op
        server.frozen_heap = contextlib.nullcontext  # type: ignore[assignment]
    track_once(cfg_path, folder, out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "ci.yaml")
    ap.add_argument("--dir", type=Path, default=None, help="results folder of the config (default: ci_scaled's)")
    ap.add_argument("--runs", type=int, default=2, help="runs per variant")
    ap.add_argument("--track", action="store_true", help="the track benchmark (the freeze), not the floods")
    ap.add_argument("--json", type=Path, default=None, help="also write the floods' summary here")
    ap.add_argument("--child", choices=["frozen", "unfrozen"], default=None, help=argparse.SUPPRESS)
    ap.add_argument("--diagnose", action="store_true", help="the cause: the tick thread with its suspects off")
    ap.add_argument("--flood-child", nargs=2, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--bare-ticker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flood_child is not None:
        flood_child(*args.flood_child)
        return
    if args.bare_ticker:
        bare_ticker()
        return
    if args.diagnose:
        run_diagnose(args.runs)
        return
    if args.child is not None:
        child(args.child, args.config, args.dir, args.out)
        return
    if not (args.track or args.dir is not None):
        run_floods(args.runs, args.json)
        return

    from softnav.io import schema

    folder = args.dir
    if folder is None:
        folder = ROOT / "results" / "ci_scaled"
        if not (folder / "lookup.h5").exists():
            from typer.testing import CliRunner

            from softnav.cli import app

            res = CliRunner().invoke(app, ["run", str(ROOT / "pipelines" / "ci_scaled.yaml")])
            if res.exit_code != 0:
                raise SystemExit(res.output)
    gaps: dict[str, list[float]] = {"frozen": [], "unfrozen": []}
    tick_s = float("nan")
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.runs):
            for variant in ("unfrozen", "frozen"):
                out = Path(tmp) / f"track_{variant}_{i}.h5"
                cmd = [sys.executable, __file__, "--child", variant, "--config", str(args.config), "--dir", str(folder)]
                subprocess.run([*cmd, "--out", str(out)], check=True)
                a = dict(schema.read_track(out).attrs)
                gap, tick_s = float(a["device_max_tick_gap_s"]) * 1e3, float(a["device_tick_s"])
                gaps[variant].append(gap)
                load = os.getloadavg()[0]
                print(f"run {i + 1} {variant:>8}: largest tick gap {gap:.1f} ms ({a['status']}, load {load:.2f})")
    out = {
        "gap_frozen_ms": max(gaps["frozen"]),
        "gap_unfrozen_ms": max(gaps["unfrozen"]),
        "ratio": max(gaps["unfrozen"]) / max(gaps["frozen"]),
        "runs_frozen_ms": gaps["frozen"],
        "runs_unfrozen_ms": gaps["unfrozen"],
        "tick_ms": tick_s * 1e3,
        "config": str(args.config),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
