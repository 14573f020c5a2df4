"""The table's held-out error against the sweep's grid: Hermite against bilinear.

    python benchmarks/bench_table.py [--config configs/ci.yaml] [--points 3 5 9 17]
                                     [--levels 0,1,2.5,...] [--work DIR]

For each grid size n, the config's sweep with ``sweep.points_per_axis = n`` (and for each
``--levels`` list a graded grid, ``sweep.levels_kpa``) (run into
``--work``, default a temporary folder; an existing file of the same config is reused) and
the error of its table at the sweep's own held-out FEM solves (``sweep.holdout_points``
seeded points on the face, /holdout of sweep.h5): the bicubic Hermite interpolant every
reader uses (softnav.lookup.interp, from the exact sensitivities) against the bilinear one
of the same samples (the baseline, measured in the same run). Also the grid spacing each
would need for 0.05 mm / 0.05 deg, from the observed order between the two finest grids.

Prints a table and writes results/reference/benchmarks/table_error_<config>.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: the issue's target (paper robot, 12 held-out points)
TARGET_MM, TARGET_DEG = 0.05, 0.05


def sweep_file(cfg_path: Path, n: int | list[float], work: Path) -> Path:
    from softnav.config import Config, load_config
    from softnav.stages.base import RunContext
    from softnav.stages.sweep import SweepStage

    cfg = load_config(cfg_path)
    data = cfg.model_dump(mode="json")
    if isinstance(n, int):
        data["sweep"].update(points_per_axis=n, store_displacements=False)
        tag = str(n)
    else:
        data["sweep"].pop("points_per_axis", None)  # unused with levels
        data["sweep"].update(levels_kpa=n, store_displacements=False)
        tag = "levels" + "_".join(f"{v:g}" for v in n)
    cfg = Config.model_validate(data)
    out = work / f"{cfg.name}_{tag}.h5"
    t0 = time.perf_counter()
    SweepStage().run(cfg, {}, out, RunContext(workers=1, resume=True))
    print(f"  sweep {tag}: {time.perf_counter() - t0:.1f} s -> {out}", flush=True)
    return out


def errors(path: Path) -> dict:
    from softnav.io import schema
    from softnav.sweep.holdout import summary, table_errors

    data = schema.read_sweep(path)
    levels = np.asarray(data.attrs["grid_levels_kpa"], float)
    out = {"points_per_axis": len(levels), "levels_kpa": levels.tolist(), "n_solved": int(data.attrs["n_solved"])}
    out["step_kpa"] = float(np.diff(levels).max())
    out["uniform"] = bool(np.allclose(np.diff(levels), np.diff(levels)[0]))
    for method in ("hermite", "linear"):
        res = table_errors(data.samples, data.holdout, method)
        assert res is not None
        out[method] = summary(*res)
    return out


def needed_step(rows: list[dict], method: str, key: str, target: float) -> float:
    """The grid step reaching ``target`` for the max error ``key``, from the order observed
    between the two finest grids (NaN if the error did not fall)."""
    (h0, e0), (h1, e1) = [(r["step_kpa"], r[method][key]) for r in [r for r in rows if r["uniform"]][-2:]]
    if not (e1 < e0):
        return float("nan")
    order = np.log(e0 / e1) / np.log(h0 / h1)
    return float(h1 * (target / e1) ** (1.0 / order)) if e1 > target else h1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "ci.yaml"))
    ap.add_argument("--points", type=int, nargs="*", default=[3, 5, 9, 17])
    ap.add_argument("--levels", action="append", default=[], help="A graded grid: comma-separated kPa from 0.")
    ap.add_argument("--work", default=None, help="Folder for the sweeps (kept); default a temporary one.")
    args = ap.parse_args()
    cfg_path = Path(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work) if args.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        grids: list = [*sorted(args.points), *([float(v) for v in lv.split(",")] for lv in args.levels)]
        rows = [errors(sweep_file(cfg_path, n, work)) for n in grids]
    print(f"{'n':>3} {'solved':>6} {'step kPa':>9} | {'Hermite max mm':>14} {'max deg':>8} {'RMS mm':>8} | "
          f"{'bilinear max mm':>15} {'max deg':>8} | ratio")  # fmt: skip
    for r in rows:
        h, lin = r["hermite"], r["linear"]
        ratio = lin["holdout_position_max_mm"] / max(h["holdout_position_max_mm"], 1e-300)
        print(
            f"{r['points_per_axis']:>3} {r['n_solved']:>6} {r['step_kpa']:>9.3f} | "
            f"{h['holdout_position_max_mm']:>14.4f} "
            f"{h['holdout_axis_max_deg']:>8.4f} {h['holdout_position_rms_mm']:>8.4f} | "
            f"{lin['holdout_position_max_mm']:>15.4f} {lin['holdout_axis_max_deg']:>8.4f} | {ratio:.1f}x"
        )
    need = {}
    if sum(r["uniform"] for r in rows) >= 2:
        for method in ("hermite", "linear"):
            need[method] = {
                "step_kpa_for_0.05mm": needed_step(rows, method, "holdout_position_max_mm", TARGET_MM),
                "step_kpa_for_0.05deg": needed_step(rows, method, "holdout_axis_max_deg", TARGET_DEG),
            }
            print(f"{method}: step for 0.05 mm {need[method]['step_kpa_for_0.05mm']:.2f} kPa, "
                  f"for 0.05 deg {need[method]['step_kpa_for_0.05deg']:.2f} kPa")  # fmt: skip
    doc = {"config": str(cfg_path), "grids": rows, "needed": need}
    out = ROOT / "results" / "reference" / "benchmarks" / f"table_error_{cfg_path.stem}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps({"output": str(out)}))


if __name__ == "__main__":
    main()
