"""Sweep throughput: softnav's sweep against the plain from-rest loop, same grid points.

    python benchmarks/bench_sweep.py [--levels 8] [--plain 6] [--full] [--json FILE]

* softnav: `softnav.sweep.engine.run_sweep` (the sweep stage's engine: continuation chains, PARDISO, 2 spawned
  workers x 1 thread) on the paper robot over the first LEVELS x LEVELS points of the
  paper's 31 x 31 grid (same 1.83 kPa spacing, so each step is a real paper step).
* baseline, measured in the same run: the plain library loop a user would write first:
  the robot assembled by felupe (softnav.fem.felupe_model), every point solved from rest
  (8 load increments, full Newton), SciPy's SuperLU per iteration (felupe's default
  solver), one process. Timed on PLAIN points drawn (seeded)
  from the same subset.
* thread split: the same subset with 1 worker x 2 threads and 2 workers x 1 thread.
* memory: peak RSS of the parent and of the workers for a 4 x 4 and a LEVELS x LEVELS
  subset: flat, because results stream to the journal and the file.
* --full: also the default paper sweep (configs/paper.yaml: 13 graded levels, 169 grid
  points, 91 solved and the rest mirror images, plus its 12 held-out points; the target is
  120 s on 2 cores).

Prints a table and one JSON line, which --json also writes to FILE (the figures docs/sweep.md
cites are results/reference/benchmarks/sweep.json, from ``--full --plain 2``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def paper_config(levels: int | None, workers_threads=None):
    from softnav.config import Config, load_config

    cfg = load_config(ROOT / "configs" / "paper.yaml")
    if levels is None:
        return cfg
    grid = np.linspace(0.0, cfg.robot.u_max_kpa, cfg.sweep.points_per_axis)[:levels]
    data = cfg.model_dump(mode="json")
    data["sweep"]["levels_kpa"] = grid.tolist()
    return Config.model_validate(data)


def softnav_sweep(levels: int | None, workers: int, threads: int) -> dict:
    """One sweep in a fresh interpreter, so that its peak RSS is its own."""
    code = f"""
import json, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, {str(ROOT / "benchmarks")!r})
from bench_sweep import paper_config
from softnav.sweep.executors import ProcessExecutor
from softnav.sweep.engine import run_sweep
if __name__ == "__main__":
    cfg = paper_config({levels!r})
    with tempfile.TemporaryDirectory() as d:
        ex = ProcessExecutor({workers}, threads={threads})
        t0 = time.perf_counter()
        s = run_sweep(cfg, Path(d) / "sweep.h5", executor=ex, resume=False)
        s["wall_s"] = time.perf_counter() - t0
        # grid points delivered per second: the solved ones and their mirror images (the
        # plain loop solves every grid point; both produce the same grid)
        s["grid_points"] = len(cfg.sweep.levels_kpa or [0] * cfg.sweep.points_per_axis) ** 2
        s["solved_pps"] = s["points_per_second"]
        s["points_per_second"] = s["grid_points"] / s["loop_seconds"]
    print("RESULT " + json.dumps(s))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(next(line for line in out.splitlines() if line.startswith("RESULT "))[7:])


def plain_loop(cfg, n_points: int, seed: int = 0) -> dict:
    from softnav.fem.felupe_model import FelupeModel
    from softnav.fem.solve import Newton, reset_to_rest
    from softnav.mesh.build import build_mesh
    from softnav.sweep.grid import grid_levels, grid_pressures

    P, _ = grid_pressures(cfg, grid_levels(cfg))
    picks = np.random.default_rng(seed).choice(len(P), size=min(n_points, len(P)), replace=False)
    model = FelupeModel.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    t0 = time.perf_counter()
    iters = []
    for m in picks:
        reset_to_rest(model)
        res = Newton(model, backend="superlu").solve(P[m], increments=cfg.solver.increments, with_sensitivity=False)
        assert res.converged, P[m]
        iters.append(res.newton_iterations)
    dt = time.perf_counter() - t0
    return {
        "points": len(picks),
        "seconds": dt,
        "points_per_second": len(picks) / dt,
        "mean_newton_iterations": float(np.mean(iters)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--levels", type=int, default=8, help="levels per axis of the subset (default 8: 64 points)")
    ap.add_argument("--plain", type=int, default=6, help="points timed with the plain loop (default 6)")
    ap.add_argument("--full", action="store_true", help="also run the default paper sweep (configs/paper.yaml)")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON line to this file")
    args = ap.parse_args()

    sub = paper_config(args.levels)
    n_sub = args.levels**2
    rows = {}
    rows["softnav 2x1"] = softnav_sweep(args.levels, 2, 1)
    rows["softnav 1x2"] = softnav_sweep(args.levels, 1, 2)
    small = softnav_sweep(4, 2, 1)
    plain = plain_loop(sub, args.plain)

    best = max(("softnav 2x1", "softnav 1x2"), key=lambda k: rows[k]["points_per_second"])
    ratio = rows[best]["points_per_second"] / plain["points_per_second"]
    print(f"paper robot, {n_sub}-point subset of the 31 x 31 grid (0..{sub.sweep.levels_kpa[-1]:.1f} kPa per axis)")
    print(f"{'run':<34}{'points/s':>10}{'s/point':>10}")
    for k in ("softnav 2x1", "softnav 1x2"):
        w, t = k.split()[1].split("x")
        r = rows[k]
        print(
            f"{'softnav sweep, ' + w + ' worker(s) x ' + t + ' thread(s)':<34}{r['points_per_second']:>10.2f}"
            f"{1 / r['points_per_second']:>10.3f}"
        )
    rate = plain["points_per_second"]
    print(f"{'plain from-rest loop (felupe+SuperLU)':<34}{rate:>10.3f}{1 / rate:>10.2f}")
    print(f"ratio softnav ({best.split()[1]}) / plain: {ratio:.1f}x")
    big = rows["softnav 2x1"]
    print(
        f"peak RSS parent / worker: {small['peak_rss_parent_mb']:.0f} / {small['peak_rss_worker_mb']:.0f} MB "
        f"at 16 points, {big['peak_rss_parent_mb']:.0f} / {big['peak_rss_worker_mb']:.0f} MB at {n_sub} points"
    )
    out = {
        "subset_points": n_sub,
        "softnav_2x1_pps": rows["softnav 2x1"]["points_per_second"],
        "softnav_1x2_pps": rows["softnav 1x2"]["points_per_second"],
        "plain_pps": plain["points_per_second"],
        "ratio": ratio,
        "peak_rss_parent_mb_16": small["peak_rss_parent_mb"],
        "peak_rss_worker_mb_16": small["peak_rss_worker_mb"],
        f"peak_rss_parent_mb_{n_sub}": rows["softnav 2x1"]["peak_rss_parent_mb"],
        f"peak_rss_worker_mb_{n_sub}": rows["softnav 2x1"]["peak_rss_worker_mb"],
    }
    if args.full:
        full = softnav_sweep(None, 2, 1)
        print(
            f"full paper grid: {full['grid_points']} points ({full['n_points']} solved, the rest mirror "
            f"images) in {full['wall_s']:.0f} s "
            f"({full['points_per_second']:.2f} points/s), peak RSS parent / worker "
            f"{full['peak_rss_parent_mb']:.0f} / {full['peak_rss_worker_mb']:.0f} MB; "
            f"plain loop would take {full['grid_points'] / plain['points_per_second'] / 60:.0f} min; "
            f"2-minute target {'met' if full['wall_s'] <= 120 else 'MISSED'}"
        )
        out.update(
            full_points=full["grid_points"],
            full_solved=full["n_points"],
            full_seconds=full["wall_s"],
            full_pps=full["points_per_second"],
            full_peak_rss_parent_mb=full["peak_rss_parent_mb"],
            full_peak_rss_worker_mb=full["peak_rss_worker_mb"],
        )
    line = json.dumps(out, sort_keys=True)
    print(line)
    if args.json is not None:
        args.json.write_text(line + "\n")


if __name__ == "__main__":
    main()
