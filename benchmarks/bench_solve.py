"""One FEM solve of the paper robot from rest: softnav's path against the plain one, in the
same run.

    python benchmarks/bench_solve.py [--pressure 55,0,0]

* softnav: the compiled 20-node kernel with the fused CSR scatter (softnav.fem.solid) and
  MKL PARDISO in symmetric mode, symbolic analysis once per pattern, a numeric
  factorisation per Newton iteration (softnav.fem.linsolve.DirectSolver).
* baseline: the same robot assembled by felupe (softnav.fem.felupe_model) and solved with
  SciPy's SuperLU (felupe's default ``spsolve`` path), i.e. what a plain felupe script does.
felupe's element has the constant (P0) cell pressure, the model the linear (P1) one, so the
tips differ by the discretisation (printed). Prints seconds, Newton iterations, the
assembly / factorisation split and the ratio, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def solve(backend: str, p):
    from softnav.config import load_config
    from softnav.fem.felupe_model import FelupeModel
    from softnav.fem.model import Model
    from softnav.fem.solve import Newton
    from softnav.mesh.build import build_mesh

    cfg = load_config(ROOT / "configs" / "paper.yaml")
    model = (Model if backend == "pardiso" else FelupeModel).build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    t0 = time.perf_counter()
    res = Newton(model, backend=backend).solve(p, increments=cfg.solver.increments, with_sensitivity=True)
    res.seconds = time.perf_counter() - t0
    assert res.converged, res.message
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pressure", default="55,0,0", help="chamber pressures in kPa")
    p = [float(v) for v in ap.parse_args().pressure.split(",")]
    fast, plain = solve("pardiso", p), solve("superlu", p)
    dx = float(np.abs(fast.pose.position_mm - plain.pose.position_mm).max())
    print(f"paper robot from rest to {p} kPa: bending {fast.pose.bending_deg:.2f} deg")
    print(f"{'solver':<28}{'seconds':>9}{'iterations':>12}{'assembly s':>12}{'factor+solve s':>16}")
    for name, r in (("softnav (kernel, PARDISO)", fast), ("plain (felupe, SuperLU)", plain)):
        fs = r.timing["factorisation_s"] + r.timing["solve_s"]
        print(f"{name:<28}{r.seconds:>9.2f}{r.newton_iterations:>12}{r.timing['assembly_s']:>12.2f}{fs:>16.2f}")
    print(f"ratio plain / softnav: {plain.seconds / fast.seconds:.2f}x; tips (P1 vs P0 cell) {dx:.3f} mm apart")
    print(
        json.dumps(
            {
                "softnav_s": fast.seconds,
                "plain_s": plain.seconds,
                "ratio": plain.seconds / fast.seconds,
                "iterations": fast.newton_iterations,
                "bending_deg": fast.pose.bending_deg,
            }
        )
    )


if __name__ == "__main__":
    main()
