"""What a coarse truth grid (``plant.points_per_axis``) costs in interpolation error.

The truth sweep of the fabricated robot solves every sector (no symmetry copies), so its
grid is ~3x the model's cost; a coarser grid is the remedy. Given one fine truth sweep
(every sector solved on n levels), the plants of the coarser grids whose levels are a
subset of the fine ones (every 2nd, 3rd, ... level) are built from its own samples, and
their tip poses compared with the FEM solutions at the fine samples they did not see.

    python studies/truth_grid_error.py truth_sweep.h5

prints, per coarse grid: points per sector, RMS and max tip-position error (mm) and max
axis error (deg) at the held-out FEM samples.
"""

from __future__ import annotations

import sys

import numpy as np

from softnav.io.schema import read_sweep
from softnav.plant.fem_plant import FemPlant


def main(path: str) -> None:
    s = read_sweep(path).samples
    u = s["pressure_kpa"]
    levels = np.unique(np.round(u, 9))
    n = len(levels)
    print(f"{path}: {len(u)} samples, {n} levels per axis (0 .. {levels[-1]:g} kPa)")
    print("levels  points/sector  pos RMS mm  pos max mm  axis max deg  held-out")
    for step in range(2, n):
        if (n - 1) % step or (n - 1) // step < 2:
            continue
        coarse = levels[::step]
        on = np.all(np.isin(np.round(u, 9), coarse), axis=1)
        plant = FemPlant({k: v[on] for k, v in s.items()})
        held = ~on & s["converged"]
        ep, ea = [], []
        for m in np.flatnonzero(held):
            x, a = plant.tip_pose(u[m])
            ep.append(np.linalg.norm(x - s["tip_position_mm"][m]))
            ea.append(np.degrees(np.arccos(np.clip(a @ s["tip_axis"][m], -1, 1))))
        ep_a = np.asarray(ep)
        print(
            f"{len(coarse):6d}  {len(coarse) ** 2:13d}  {np.sqrt(np.mean(ep_a**2)):10.3f}  {ep_a.max():10.3f}"
            f"  {max(ea):12.3f}  {len(ep):8d}"
        )


if __name__ == "__main__":
    main(sys.argv[1])
