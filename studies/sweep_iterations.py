"""Newton iterations per point of a sweep over the first LEVELS x LEVELS points of the paper
grid (the cause of the sweep's time, independent of the machine's load).

    python studies/sweep_iterations.py [--levels 12] [--workers 2]

Prints the points, the wall time, the mean and maximum Newton iterations per solved point and
the mean solve time. Measured 2026-12-16 (12 levels, 144 points): 3.22 iterations per point with
the old wrap (commit f4605be), 3.78 with the closed hoop rings carrying compression, 6.03 with
the tension-only rings (the model today), 6.88 with a 1e-6 slack ramp.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    from softnav.config import Config, load_config
    from softnav.io import schema
    from softnav.sweep.engine import run_sweep

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", type=int, default=12)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    cfg = load_config(ROOT / "configs" / "paper.yaml")
    grid = np.linspace(0.0, cfg.robot.u_max_kpa, cfg.sweep.points_per_axis)[: args.levels]
    data = cfg.model_dump(mode="json")
    data["sweep"].update(levels_kpa=grid.tolist(), store_displacements=False)
    cfg = Config.model_validate(data)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = run_sweep(cfg, Path(tmp) / "sweep.h5", workers=args.workers, resume=False)
        dt = time.perf_counter() - t0
        smp = schema.read_sweep(Path(tmp) / "sweep.h5").samples
    solved = ~smp["derived"].astype(bool)
    it = smp["newton_iterations"][solved]
    print(
        f"{s['n_points']} points in {dt:.1f} s; Newton iterations per point mean {it.mean():.2f}, "
        f"max {it.max()}; solve {smp['solve_seconds'][solved].mean():.3f} s per point"
    )


if __name__ == "__main__":
    main()
