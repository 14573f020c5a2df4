"""The control loop's deadline misses with OpenIGTLink publishing off, on, and to a stalled
client; the tracker's latency over the device link and over OpenIGTLink.

    python benchmarks/bench_igtl.py [--runs 2] [--steps 500] [--json results/reference/benchmarks/igtl.json]

Setup (the one of tests/integration/test_igtl.py): configs/ci.yaml at 50 Hz on the
figure-eight, the controller on a constant-curvature lookup, the robot a 10 % stiffer
constant-curvature plant served by ``softnav pump-sim --igtl-port`` in a process of its
own. Each run is ``softnav track`` (the track stage, in this process) on the pump-sim's
pty, one variant after the other, alternating, ``--runs`` times:

* ``off`` (the baseline): the rig's tracker on the device link, no publishing;
* ``on``: the same with ``--publish-igtl`` and a pyigtl client reading every message;
* ``stalled``: ``--publish-igtl`` with a client that connects and never reads (a frozen
  Slicer);
* ``igtl``: ``--tracker igtl://127.0.0.1:A`` (the pump-sim's PLUS-style stream), publishing on.

Printed per run: the control process's CPU time per step (the whole run: loading, the
loop and, for ``igtl``, pyigtl's client thread; the publisher's process not counted: the
cost publishing adds to the control process, which a machine's load does not change), the
loop's deadline misses (``overruns``: a step started more than one
period late), the steps later than half a period, the 99th percentile of the step period,
the pointing error's RMS, the tracker latency (median, p95, max, ms; the rig: half the
round trip of GET_POSE, the igtl stream: above its least delay) and the age of the readings
used (median, max). The last line is one JSON object (also written to ``--json``): per
variant the summed misses and late steps over the runs, the median CPU per step, the largest p99 period, the
latency figures of the last run, and the ratios of misses on / off and stalled / off
(``null`` when ``off`` had none: then the count itself is the figure).

Run on an otherwise idle machine: a loaded one adds misses to every variant.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 50.0
VARIANTS = ("off", "on", "stalled", "igtl")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def setup(d: Path, steps: int) -> Path:
    from softnav.config import load_config
    from softnav.io import schema
    from softnav.plant.synthetic import pcc_sweep_data
    from softnav.stages import LOOKUP
    from softnav.stages.base import RunContext

    cfg = load_config(ROOT / "configs" / "ci.yaml")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(cfg.robot.u_max_kpa, 15))
    schema.write_sweep(d / "truth.h5", pcc_sweep_data(cfg.robot.u_max_kpa, 21, bend_rad_per_kpa=2.2 / 66.0))
    LOOKUP.run(cfg, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    cfg = cfg.model_copy(
        update={
            "track": cfg.track.model_copy(update={"rate_hz": RATE_HZ, "max_steps": steps}),
            "trajectory": cfg.trajectory.model_copy(
                update={"kind": "figure_eight", "points_per_loop": steps + 1, "loops": 1, "size_deg": 40.0}
            ),
            "controller": cfg.controller.model_copy(update={"gain": 1.0}),
        }
    )
    (d / "cfg.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    return d / "cfg.yaml"


READER = """
import socket, sys, time
port, stalled = int(sys.argv[1]), sys.argv[2] == "1"
if stalled:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    while True:
        try:
            s.connect(("127.0.0.1", port))
            break
        except OSError:
            time.sleep(0.01)
    sys.stdin.read()
    print(0)
else:
    import threading, pyigtl
    c, n, stop = pyigtl.OpenIGTLinkClient("127.0.0.1", port), [0], threading.Event()
    def read():
        while not stop.is_set():
            if c.wait_for_message("TipToTracker", timeout=0.005) is not None:
                n[0] += 1
    t = threading.Thread(target=read, daemon=True)
    t.start()
    sys.stdin.read()
    stop.set()
    t.join()
    print(n[0])
    c.stop()
"""


class Reader:
    """Slicer's side in a process of its own: a pyigtl client taking every TipToTracker
    (``on``), or a socket that connects and never reads (``stalled``)."""

    def __init__(self, port: int, stalled: bool) -> None:
        self.stalled, self.count = stalled, 0
        cmd = [sys.executable, "-c", READER, str(port), "1" if stalled else "0"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def close(self) -> None:
        out, _ = self.proc.communicate("", timeout=20)
        self.count = int(out.strip() or 0)


def run_once(cfg_file: Path, d: Path, pty: str, igtl_port: int, variant: str, k: int) -> dict:
    from softnav.config import load_config
    from softnav.io import schema
    from softnav.stages import TRACK
    from softnav.stages.base import RunContext
    from softnav.stages.track import LabOptions

    cfg = load_config(cfg_file)
    publish = None if variant == "off" else free_port()
    tracker = f"igtl://127.0.0.1:{igtl_port}" if variant == "igtl" else None
    reader = Reader(publish, variant == "stalled") if publish is not None else None
    out = d / f"{variant}-{k}.h5"
    try:
        ctx = RunContext(port=pty, options=LabOptions(tracker=tracker, publish_igtl=publish))
        cpu0 = time.process_time()
        info = TRACK.run(cfg, {"lookup": d / "lookup.h5"}, out, ctx)
        cpu = time.process_time() - cpu0
    finally:
        if reader is not None:
            reader.close()
    data = schema.read_track(info.output)
    gaps = np.diff(np.asarray(data.steps["time_s"]))
    a = data.attrs
    return {
        "status": info.status,
        "cpu_ms_per_step": 1e3 * cpu / max(1, info.steps),
        "overruns": int(info.overruns),
        "late_steps": int(np.sum(gaps > 1.5 / RATE_HZ)),
        "period_p99_ms": float(np.percentile(gaps, 99) * 1e3),
        "rms_error_mm": float(info.rms_error_mm),
        "latency_median_ms": float(a.get("tracker_latency_median_ms", np.nan)),
        "latency_p95_ms": float(a.get("tracker_latency_p95_ms", np.nan)),
        "latency_max_ms": float(a.get("tracker_latency_max_ms", np.nan)),
        "age_median_ms": float(a.get("pose_age_median_ms", np.nan)),
        "age_max_ms": float(a.get("pose_age_max_ms", np.nan)),
        "published": int(a.get("publish_sent", 0)),
        "received": reader.count if reader is not None and not reader.stalled else 0,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        cfg_file = setup(d, args.steps)
        igtl_port = free_port()
        cmd = [sys.executable, "-c", "from softnav.cli import app; app(prog_name='softnav')", "pump-sim"]
        cmd += [str(cfg_file), "--truth", str(d / "truth.h5"), "--igtl-port", str(igtl_port)]
        sim = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            pty = sim.stdout.readline().strip()
            for k in range(args.runs):
                for variant in VARIANTS:
                    r = run_once(cfg_file, d, pty, igtl_port, variant, k)
                    results[variant].append(r)
                    print(variant, k, json.dumps(r))
        finally:
            sim.terminate()
            sim.wait(10)
    summary: dict = {"rate_hz": RATE_HZ, "steps": args.steps, "runs": args.runs, "load_avg_1min": os.getloadavg()[0]}
    for v, rs in results.items():
        summary[v] = {
            "overruns": sum(r["overruns"] for r in rs),
            "late_steps": sum(r["late_steps"] for r in rs),
            "period_p99_ms": max(r["period_p99_ms"] for r in rs),
            "cpu_ms_per_step": float(np.median([r["cpu_ms_per_step"] for r in rs])),
            **{key: rs[-1][key] for key in ("latency_median_ms", "latency_p95_ms", "latency_max_ms", "age_max_ms")},
        }
    off = summary["off"]["overruns"]
    summary["ratio_on_off"] = summary["on"]["overruns"] / off if off else None
    summary["ratio_stalled_off"] = summary["stalled"]["overruns"] / off if off else None
    line = json.dumps(summary, sort_keys=True)
    print(line)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(line + "\n")


if __name__ == "__main__":
    main()
