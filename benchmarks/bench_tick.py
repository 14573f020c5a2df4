"""The simulated device's largest tick gap in a real-time track, with the loaded heap frozen
(``softnav.plant.server.frozen_heap``, what every real-time run does) against the same run
with the freeze switched off, alternating, each run in a fresh process (as ``softnav track``
runs: whether a full collection falls inside the run depends on the process's history).

    python benchmarks/bench_tick.py --dir RESULTS [--config CONFIG] [--runs 2]

``RESULTS`` is a ``softnav run`` results folder of ``CONFIG`` holding lookup.h5 and
truth_sweep.h5, and with ``plant.model: rom`` / ``controller.jacobian: online`` also
truth_rom.h5 / rom.h5 (the paper figures in the README: the paper config with
``plant.model: rom``, ``controller.jacobian: online``, whose builds
take ~45 min of both cores). Default: configs/ci.yaml, whose results folder is made first
(``softnav run pipelines/ci_scaled.yaml`` builds it in results/ci_scaled, ~20 s).

Each run is the track stage at the config's own settings (real time, 2 ms tick); the figure
is ``device_max_tick_gap_s`` of its track.h5. The last line is one JSON object:
gap_frozen_ms, gap_unfrozen_ms (max over the runs), their per-run lists and the ratio
unfrozen / frozen. Run it on an otherwise idle machine: a loaded one widens both.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
    ap.add_argument("--child", choices=["frozen", "unfrozen"], default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        child(args.child, args.config, args.dir, args.out)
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
