"""How far the simulated robot (the table plant, softnav.plant.fem_plant.FemPlant) is from
a direct FEM solve of its own robot, at random pressures in [0, u_max]^3.

    python benchmarks/bench_plant_fidelity.py CONFIG TRUTH_SWEEP.h5 [--points 12] [--seed 3]

CONFIG is the config the truth sweep was made for (its ``plant_config``: the fabricated
robot, its tilted gravity); TRUTH_SWEEP.h5 its truth sweep, made with
``plant.common_levels`` (the common-mode layers). Two plants are built from the same file:
the layered one (every row) and, as the baseline measured in the same run, the plant of
the two-chamber grids alone (the rows with min(u) = 0: the first-order common-mode rule).
Both are compared with ``solve_from_rest`` of the plant's robot at the same pressures.
Prints a row per pressure and, last, one JSON object: max / median tip-position error
(mm) and max axis error (deg) of each plant, and their ratio.

``--band``: the pressures are drawn where the layered map changes rule instead of
uniformly: a common mode m between two layers c_j < m < c_j+1 and a residual whose
largest component lies within one grid cell of layer j+1's upper end (where
softnav.plant.fem_plant.PoseMap switches from the Hermite between layers to the Taylor
step; measured on the ci truth sweep, docs/probe.md: the Taylor side is up to 1.0 mm off
the FEM, and the map jumps by up to 0.38 mm at the switch).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from softnav.config import load_config
from softnav.fem.model import Model
from softnav.fem.solve import solve_from_rest
from softnav.io.schema import read_sweep
from softnav.mesh.build import build_mesh
from softnav.plant.fem_plant import FemPlant, plant_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("truth")
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--band", action="store_true", help="draw the pressures in the layers' switch band")
    a = ap.parse_args()
    cfg = load_config(a.config)
    pc = plant_config(cfg)
    samples = read_sweep(a.truth).samples
    first = samples["pressure_kpa"].min(axis=1) <= 1e-9
    plants = {
        "layers": FemPlant(samples),
        "first_order": FemPlant({k: np.asarray(v)[first] for k, v in samples.items()}),
    }
    print(f"{a.truth}: {len(first)} samples, layers {plants['layers'].info['common_layers_kpa']} kPa")
    model = Model.build(build_mesh(pc.robot), pc.robot, pc.solver)
    rng = np.random.default_rng(a.seed)
    errs: dict = {k: ([], []) for k in plants}
    print("pressure kPa              min(u)   | layers mm  deg | first-order mm  deg")
    layers = plants["layers"].pose_map._layers
    n = cfg.robot.geometry.n_chambers
    low = np.asarray(samples["pressure_kpa"]).min(axis=1)

    def spacing(c: float) -> float:  # the smallest level spacing of the layer at c
        lv = np.unique(np.round(np.asarray(samples["pressure_kpa"])[np.abs(low - c) < 1e-6] - c, 6))
        return float(np.diff(lv)[np.diff(lv) > 1e-3].min())

    for _ in range(a.points):
        p = rng.uniform(0.0, cfg.robot.u_max_kpa, n)
        if a.band:
            j = int(rng.integers(0, len(layers) - 1))
            m = rng.uniform(layers[j].common_kpa, layers[j + 1].common_kpa)
            up, dl = layers[j + 1].upper_kpa, spacing(layers[j + 1].common_kpa)
            r = np.zeros(n)
            r[1:] = rng.uniform(0.0, up + dl, n - 1)
            r[1 + int(rng.integers(0, n - 1))] = rng.uniform(up - 1.5 * dl, up + dl)
            p = np.clip(m + np.roll(r, int(rng.integers(0, n))), 0.0, cfg.robot.u_max_kpa)
        r = solve_from_rest(model, p)
        if not r.converged or r.pose is None:
            print(f"{np.round(p, 1)}: FEM did not converge, skipped")
            continue
        row = []
        for name, plant in plants.items():
            x, ax = plant.tip_pose(p)
            e = float(np.linalg.norm(x - r.pose.position_mm))
            d = float(np.degrees(np.arccos(np.clip(ax @ r.pose.axis, -1.0, 1.0))))
            errs[name][0].append(e)
            errs[name][1].append(d)
            row.append(f"{e:8.3f} {d:6.3f}")
        print(f"{np.array2string(p, precision=1):26s} {p.min():6.1f}   | {row[0]}     | {row[1]}")
    out = {"points": len(errs["layers"][0])}
    for name, (e, d) in errs.items():
        out[f"{name}_position_max_mm"] = max(e)
        out[f"{name}_position_median_mm"] = float(np.median(e))
        out[f"{name}_axis_max_deg"] = max(d)
    out["ratio_max"] = out["first_order_position_max_mm"] / out["layers_position_max_mm"]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
