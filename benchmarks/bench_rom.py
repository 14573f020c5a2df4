"""The hyper-reduced model against the full FEM, in one run, on the paper robot (issue 12).

    python benchmarks/bench_rom.py [--sweep SWEEP.h5] [--rom ROM.h5] [--points 20] [--steps 400]

* The model: the lattice-cell bases of softnav.rom.local.
* Build: ``softnav rom`` on the sweep (timed; skipped with --rom). Without --sweep, the
  paper sweep with displacement snapshots is made first into benchmarks/.cache/ (about
  3.5 min of both cores idle) and reused by later runs.
* Warm-started solve: a figure-eight of control steps in pressure space (the bending plane
  direction and magnitude of a Lissajous eight, ``--steps`` per loop, the paper's 400 by
  default), each solve from the previous step's state, with the tip sensitivities: the
  reduced Newton (``softnav.rom.model.ReducedNewton``, tangent predictor, one step)
  against the full warm-started Newton as the sweep's continuation runs it (tangent
  predictor, one load increment; ``softnav.sweep.worker``) on the same steps (the first
  ``--fem-steps`` of them: a full solve costs ~0.2 s).
* Accuracy: tip position and axis of the reduced model against full FEM solves at
  ``--points`` random pressures drawn uniformly from [0, u_max]^3 (seeded, not grid points).

The last line is one JSON object: rom_solve_median_ms, fem_solve_median_ms, ratio,
tip_error_max_mm, axis_error_max_deg, and the rest of the figures. Wall-clock medians
are the figures; the process CPU times beside them tell how much a loaded machine
inflated them. Run with OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 for the one-core figure.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / "benchmarks" / ".cache"


def paper_config(config: Path):
    from softnav.config import load_config

    cfg = load_config(config)
    return cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"store_displacements": True})})


def eight_pressures(cfg, steps: int) -> np.ndarray:
    """(steps, N) kPa: p_k = p0 + g (x cos(2 pi k/N) + y sin(2 pi k/N)) along the eight
    (x, y) = (sin t, sin t cos t), p0 = 0.4 u_max, g = 0.35 u_max, clipped to [0, u_max]."""
    N, um = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    t = 2 * math.pi * np.arange(steps) / steps
    x, y = np.sin(t), np.sin(t) * np.cos(t)
    ang = 2 * math.pi * np.arange(N) / N
    P = 0.4 * um + 0.35 * um * (np.outer(x, np.cos(ang)) + np.outer(y, np.sin(ang)))
    return np.clip(P, 0.0, um)


def load_avg() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.yaml")
    ap.add_argument("--sweep", type=Path, default=None, help="sweep.h5 with displacements (default: make one)")
    ap.add_argument("--rom", type=Path, default=None, help="rom.h5 of the config (default: build and time it)")
    ap.add_argument("--points", type=int, default=20, help="random held-out pressures")
    ap.add_argument("--steps", type=int, default=400, help="figure-eight steps per loop")
    ap.add_argument("--fem-steps", type=int, default=30, help="of those, solved by the full FEM too")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--local-ecsw", default=None, help="rom.local_ecsw_tolerance ('none': every cell)")
    args = ap.parse_args()

    from softnav.fem.solve import Newton
    from softnav.rom.basis import rotation_maps
    from softnav.rom.build import SnapshotSet, fem_solve_near, read_snapshots
    from softnav.stages import ROM, SWEEP
    from softnav.stages.base import RunContext
    from softnav.stages.rom import load_rom

    cfg = paper_config(args.config)
    rom_update: dict = {}
    if args.local_ecsw is not None:
        rom_update["local_ecsw_tolerance"] = None if args.local_ecsw == "none" else float(args.local_ecsw)
    cfg = cfg.model_copy(update={"rom": cfg.rom.model_copy(update=rom_update)})
    print(f"rom.local_ecsw_tolerance: {cfg.rom.local_ecsw_tolerance}")
    print(f"load average at start: {load_avg()}")
    sweep = args.sweep
    if sweep is None:
        CACHE.mkdir(parents=True, exist_ok=True)
        sweep = CACHE / f"{cfg.name}_sweep_disp.h5"
        print(SWEEP.run(cfg, {}, sweep, RunContext(progress=None)).line())
    build_s = None
    rom_path = args.rom
    if rom_path is None:
        rom_path = CACHE / f"{cfg.name}_local_{cfg.rom.local_ecsw_tolerance}_rom.h5"
        CACHE.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        print(ROM.run(cfg, {"sweep": sweep}, rom_path, RunContext(progress=None)).line())
        build_s = time.perf_counter() - t
        print(f"softnav rom: {build_s:.1f} s (load {load_avg()})")
    rom, model, data = load_rom(cfg, rom_path)

    # warm-started figure-eight steps
    path = eight_pressures(cfg, args.steps)
    rn = rom.newton(cfg.solver)
    rn.solve(path[0], with_sensitivity=True)
    rom_ms, rom_cpu, rom_ms_nosens, rom_it = [], [], [], []
    for p in np.concatenate([path[1:], path[:1]]):
        t, c = time.perf_counter(), time.process_time()
        res = rn.solve(p, with_sensitivity=True)
        rom_ms.append((time.perf_counter() - t) * 1e3)
        rom_cpu.append((time.process_time() - c) * 1e3)
        rom_it.append(res.newton_iterations)
        assert res.converged, res.message
    rn.solve(path[0])
    for p in np.concatenate([path[1:], path[:1]]):
        t = time.perf_counter()
        rn.solve(p)
        rom_ms_nosens.append((time.perf_counter() - t) * 1e3)
    P, U = read_snapshots(sweep, cfg)
    snaps = SnapshotSet(P, U, rotation_maps(model.mesh.points, cfg.robot.geometry.n_chambers))
    res0 = fem_solve_near(model, snaps, path[0])
    assert res0.converged
    newton = Newton(model)
    newton.p_kpa, newton.gscale = path[0].copy(), 1.0
    newton.solve(path[0], with_sensitivity=True)
    fem_ms, fem_cpu, fem_it = [], [], []
    prev = path[0]
    for p in path[1 : 1 + args.fem_steps]:
        t, c = time.perf_counter(), time.process_time()
        # the sweep's continuation step (softnav.sweep.worker): tangent predictor, one increment
        model.advance(newton.dU_dp @ (p - prev))
        r = newton.solve(p, increments=1, with_sensitivity=True)
        prev = p
        fem_ms.append((time.perf_counter() - t) * 1e3)
        fem_cpu.append((time.process_time() - c) * 1e3)
        fem_it.append(r.newton_iterations)
        assert r.converged, r.message
    print(f"warm-started step solves (load {load_avg()}):")
    print(
        f"  reduced: median {np.median(rom_ms):.3f} ms with sensitivities ({np.median(rom_ms_nosens):.3f} ms "
        f"without), {np.mean(rom_it):.2f} Newton iterations, {len(rom_ms)} steps"
    )
    print(f"  CPU time of the process: reduced {np.median(rom_cpu):.3f} ms, full {np.median(fem_cpu):.1f} ms")
    print(
        f"  full FEM: median {np.median(fem_ms):.1f} ms, {np.mean(fem_it):.2f} Newton iterations, {len(fem_ms)} steps"
    )

    # accuracy at random held-out pressures
    rng = np.random.default_rng(args.seed)
    Ptest = rng.uniform(0.0, cfg.robot.u_max_kpa, size=(args.points, cfg.robot.geometry.n_chambers))
    pos_err, ax_err = [], []
    for p in Ptest:
        f = fem_solve_near(model, snaps, p)
        assert f.converged, f.message
        r = rom.newton(cfg.solver).solve(p)
        assert r.converged and r.pose is not None, r.message
        pos_err.append(float(np.linalg.norm(r.pose.position_mm - f.pose.position_mm)))
        ax_err.append(math.degrees(math.acos(float(np.clip(r.pose.axis @ f.pose.axis, -1.0, 1.0)))))
    pos_err_a, ax_err_a = np.asarray(pos_err), np.asarray(ax_err)
    print(
        f"held-out random pressures ({args.points}): tip error max {pos_err_a.max():.3f} mm (median "
        f"{np.median(pos_err_a):.3f}), axis error max {ax_err_a.max():.3f} deg (median {np.median(ax_err_a):.3f})"
    )
    a = data.attrs
    out = {
        "rom_solve_median_ms": float(np.median(rom_ms)),
        "rom_solve_no_sensitivity_median_ms": float(np.median(rom_ms_nosens)),
        "fem_solve_median_ms": float(np.median(fem_ms)),
        "rom_solve_cpu_median_ms": float(np.median(rom_cpu)),
        "fem_solve_cpu_median_ms": float(np.median(fem_cpu)),
        "ratio": float(np.median(fem_ms) / np.median(rom_ms)),
        "tip_error_max_mm": float(pos_err_a.max()),
        "tip_error_median_mm": float(np.median(pos_err_a)),
        "axis_error_max_deg": float(ax_err_a.max()),
        "axis_error_median_deg": float(np.median(ax_err_a)),
        "rom_newton_iterations_mean": float(np.mean(rom_it)),
        "fem_newton_iterations_mean": float(np.mean(fem_it)),
        "basis_size": int(a["basis_size"]),
        "sampled_cells": (
            len(rom.sample.hexes)
            if getattr(rom, "boxes", None) is None
            else [int(min(len(b[0]) for b in rom.boxes.values())), int(max(len(b[0]) for b in rom.boxes.values()))]
        ),
        "sampled_fibre_points": len(rom.sample.fibres),
        "sampled_faces": int(sum(len(f) for f in rom.sample.faces)),
        "rom_build_s": build_s,
        "load_average": load_avg(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
