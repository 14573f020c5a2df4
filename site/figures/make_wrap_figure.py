"""Draw the strain wrap's trusses on the mesh: docs/figures/wrap.png.

usage: python docs/figures/make_wrap_figure.py [CONFIG] [OUTPUT]
(defaults: configs/paper.yaml, docs/figures/wrap.png)

(a) the mesh's edges (grey) and the wrap's trusses (red: closed hoop rings on each
chamber's outer circle, one per node ring above the clamped base); (b) the cross-section
with one layer of rings; (c) one chamber's wrap unrolled (angle around the chamber vs
height), the rings against the previous discretisation (a helix of one turn per element
layer: 7 hoop chords and one chord climbing a whole layer at ~65 deg) and the real
winding's lead (1 mm pitch on 4 mm: 2.3 deg).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from mpl_toolkits.mplot3d.art3d import Line3DCollection

from softnav.config import load_config
from softnav.mesh.build import build_mesh, summary

ROOT = Path(__file__).resolve().parents[2]
_HEX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


def hex_edges(hexes: np.ndarray) -> np.ndarray:
    """Unique edges (e, 2) int of the hexahedra."""
    e = np.sort(hexes[:, _HEX_EDGES].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0)


def main(config: Path, output: Path) -> None:
    """Draw the wrap figure of the robot in ``config`` to ``output`` (PNG)."""
    cfg = load_config(config)
    robot = cfg.robot
    mesh = build_mesh(robot)
    info = summary(mesh, robot)
    P, T = mesh.points, mesh.trusses
    g, d, w = robot.geometry, robot.divisions, robot.wrapping
    fig = plt.figure(figsize=(14, 5.4))

    gs = fig.add_gridspec(1, 3, width_ratios=[1.25, 1.0, 1.15])
    ax = fig.add_subplot(gs[0], projection="3d")
    R = g.outer_radius_mm
    zmax = 4 * (g.length_mm - g.tip_cap_mm) / d.axial_layers + 1e-9  # the lowest 4 layers
    E = hex_edges(mesh.hexes[mesh.hex_layer < 4])
    ax.add_collection3d(Line3DCollection(P[E], colors="0.45", linewidths=0.3, alpha=0.5))
    low = T[P[T[:, 0], 2] <= zmax]
    ax.add_collection3d(Line3DCollection(P[low], colors="tab:red", linewidths=1.6))
    ax.set(xlim=(-R, R), ylim=(-R, R), zlim=(0, zmax), xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)")
    ax.set_box_aspect((2 * R, 2 * R, zmax))
    ax.view_init(elev=22, azim=-58)
    ax.grid(False)
    ax.set_title(
        f"(a) {cfg.name}, lowest 4 of {d.axial_layers} layers: mesh edges and trusses\n"
        f"({info['hexahedra']} hexahedra; {info['trusses']} trusses = {info['truss_rings']} closed rings"
        f" of {info['truss_chords_per_ring']} chords)",
        fontsize=9,
    )

    ax = fig.add_subplot(gs[1])
    bottom = mesh.hexes[mesh.hex_layer == 0][:, :4]
    quads = P[bottom][:, :, :2]
    for q in quads:
        ax.fill(q[:, 0], q[:, 1], facecolor="0.93", edgecolor="0.5", linewidth=0.4)
    z1 = np.unique(P[T[:, 0], 2]).min()
    ring = T[np.isclose(P[T[:, 0], 2], z1)]
    for a, b in ring:
        ax.plot(P[[a, b], 0], P[[a, b], 1], color="tab:red", linewidth=1.6)
    ax.set_aspect("equal")
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    ax.set_title(
        f"(b) section, rings at z = {z1:.2f} mm\n(chamber outer radius {g.chamber_outer_radius_mm} mm)", fontsize=9
    )

    ax = fig.add_subplot(gs[2])
    ns, na = d.chamber_segments, d.axial_layers
    h = (g.length_mm - g.tip_cap_mm) / na
    ro = g.chamber_outer_radius_mm
    s = 2 * math.pi * ro  # unrolled circumference, mm
    shown = 3  # layers drawn
    for j in range(1, shown + 1):  # the rings
        ax.plot([0, s], [j * h, j * h], color="tab:red", linewidth=2.0, label="rings (now)" if j == 1 else None)
    for j in range(shown):  # the old helix: ns - 1 hoop chords, then one climbing chord
        arc = np.arange(ns) / ns * s
        ax.plot(
            arc,
            np.full(ns, j * h),
            color="tab:blue",
            linewidth=1.0,
            linestyle="--",
            label="old: 7 hoop chords + 1 climbing chord" if j == 0 else None,
        )
        ax.plot([arc[-1], s], [j * h, (j + 1) * h], color="tab:blue", linewidth=1.0, linestyle="--")
    lead = math.degrees(math.atan(w.wrap_pitch_mm / s))
    zz = np.arange(0, shown * h + 1e-9, w.wrap_pitch_mm)
    for z0 in zz:
        ax.plot(
            [0, s],
            [z0, z0 + w.wrap_pitch_mm],
            color="0.3",
            linewidth=0.5,
            label=f"real winding: pitch {w.wrap_pitch_mm} mm, lead {lead:.1f} deg" if z0 == 0 else None,
        )
    ax.set(xlim=(0, s), ylim=(0, shown * h + 6.0), xlabel="around the chamber (mm, unrolled)", ylabel="z (mm)")
    ax.set_title(
        f"(c) one chamber unrolled: rings every {h:.2f} mm,\n"
        f"each of {h / w.wrap_pitch_mm:.1f} windings' area (end ring half)",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=7, framealpha=0.9)
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=130)


if __name__ == "__main__":
    args = sys.argv[1:]
    main(
        Path(args[0]) if args else ROOT / "configs" / "paper.yaml",
        Path(args[1]) if len(args) > 1 else ROOT / "docs" / "figures" / "wrap.png",
    )
