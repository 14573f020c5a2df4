"""The paper's figures 6-9 from arrays (the only module that imports matplotlib).

Each ``figN_*`` function takes plain arrays and a title and returns a matplotlib Figure;
:func:`save_figure` writes it as PNG and PDF (temporary sibling + rename).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

#: the six faces of a VTK-ordered hexahedron
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, out_dir: str | Path, stem: str) -> list[Path]:
    """Write ``stem.png`` (150 dpi) and ``stem.pdf`` into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    paths = []
    for ext in ("png", "pdf"):
        path = out / f"{stem}.{ext}"
        tmp = out / f".{stem}.tmp-{os.getpid()}.{ext}"
        fig.savefig(tmp, dpi=150, bbox_inches="tight", metadata=_metadata(ext))
        os.replace(tmp, path)
        paths.append(path)
    _plt().close(fig)
    return paths


def _metadata(ext: str) -> dict:
    # no timestamps inside outputs: the same inputs give the same files
    return {"CreationDate": None} if ext == "pdf" else {"Software": None}


# ----------------------------------------------------------------------------- Fig. 6


def pressure_grid(pressure_kpa: np.ndarray, values: np.ndarray, chambers=(0, 1), decimals: int = 6):
    """Arrange samples of a two-chamber sweep on their grid.

    Parameters
    ----------
    pressure_kpa : (M, N) float
    values : (M,) or (M, k) float
    chambers : the two swept chamber indices; samples with any other chamber pressurised
        are left out.

    Returns
    -------
    x : (nx,) levels of ``chambers[0]``, y : (ny,) levels of ``chambers[1]``,
    grid : (ny, nx) or (ny, nx, k) float, NaN where no sample.
    """
    p = np.asarray(pressure_kpa, float)
    v = np.asarray(values, float)
    if p.ndim != 2 or v.shape[0] != p.shape[0]:
        raise ValueError(f"pressure_kpa (M, N) and values (M, ...) expected, got {p.shape} and {v.shape}")
    a, b = chambers
    others = [k for k in range(p.shape[1]) if k not in (a, b)]
    keep = np.all(p[:, others] == 0, axis=1) if others else np.ones(len(p), bool)
    pa, pb = np.round(p[keep, a], decimals), np.round(p[keep, b], decimals)
    x, ix = np.unique(pa, return_inverse=True)
    y, iy = np.unique(pb, return_inverse=True)
    grid = np.full((len(y), len(x), *v.shape[1:]), np.nan)
    grid[iy, ix] = v[keep]
    return x, y, grid


def fig6_angle_maps(pressure_kpa, bending_deg, steering_deg, chambers=(0, 1), title: str = ""):
    """Bending (upper) and steering (lower) angle over the two swept chamber pressures."""
    plt = _plt()
    x, y, g = pressure_grid(pressure_kpa, np.column_stack([bending_deg, steering_deg]), chambers)
    fig, axes = plt.subplots(2, 1, figsize=(5.6, 8.4), constrained_layout=True)
    specs = [
        (g[..., 0], "bending angle (deg)", "viridis", None),
        (g[..., 1], "steering angle (deg)", "twilight", (-180.0, 180.0)),
    ]
    for ax, (z, label, cmap, lim) in zip(axes, specs):
        kw = {"vmin": lim[0], "vmax": lim[1]} if lim else {}
        mesh = ax.pcolormesh(x, y, z, shading="nearest", cmap=cmap, **kw)
        fig.colorbar(mesh, ax=ax, label=label)
        ax.set_xlabel(f"chamber {chambers[0] + 1} pressure (kPa)")
        ax.set_ylabel(f"chamber {chambers[1] + 1} pressure (kPa)")
        ax.set_aspect("equal")
        ax.set_title(label.split(" (")[0].capitalize())
    fig.suptitle(f"Fig. 6  FEM sweep: {title}" if title else "Fig. 6  FEM sweep")
    return fig


# ----------------------------------------------------------------------------- Fig. 7


def boundary_faces(hexes: np.ndarray) -> np.ndarray:
    """(f, 4) int: the quadrilateral faces (by their corners) that belong to exactly one
    hexahedron (outer surface and chamber walls), oriented as in the owning element.
    hexes : (h, 8) or (h, 20) int, VTK order (a quadratic cell's corners come first)."""
    h = np.asarray(hexes)
    if h.ndim != 2 or h.shape[1] not in (8, 20):
        raise ValueError(f"hexes: expected (h, 8) or (h, 20), got {h.shape}")
    faces = h[:, HEX_FACES].reshape(-1, 4)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.ravel()] == 1]


def fig7_deformed_shapes(shapes, hexes: np.ndarray, title: str = ""):
    """3-D renders of the deformed mesh.

    Parameters
    ----------
    shapes : list of (label, points (n, 3) float mm) — one panel each
    hexes : (h, 8) or (h, 20) int, VTK order
    """
    plt = _plt()
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = boundary_faces(hexes)
    allp = np.concatenate([p for _, p in shapes])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    fig = plt.figure(figsize=(3.2 * len(shapes), 4.4), constrained_layout=True)
    for k, (label, pts) in enumerate(shapes):
        ax = fig.add_subplot(1, len(shapes), k + 1, projection="3d")
        poly = Poly3DCollection(pts[faces], facecolors="#f2c38b", edgecolors="#6b4a2b", linewidths=0.15, shade=True)
        ax.add_collection3d(poly)
        for i, name in enumerate("xyz"):
            getattr(ax, f"set_{name}lim")(centre[i] - half, centre[i] + half)
            getattr(ax, f"set_{name}label")(f"{name} (mm)")
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=15, azim=-60)
        ax.set_title(label, fontsize=9)
    fig.suptitle(f"Fig. 7  deformed FEM mesh: {title}" if title else "Fig. 7  deformed FEM mesh")
    return fig


# ----------------------------------------------------------------------------- Fig. 8


def _sphere_cap(center, radius, directions, margin_deg: float = 8.0, n: int = 25):
    """A wireframe patch of the sphere covering ``directions`` (k, 3) unit vectors."""
    d = directions.mean(axis=0)
    d /= np.linalg.norm(d)
    ang = np.degrees(np.arccos(np.clip(directions @ d, -1, 1))).max() + margin_deg
    e1 = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    th, ph = np.meshgrid(np.radians(np.linspace(0, min(ang, 180.0), n)), np.linspace(0, 2 * np.pi, 2 * n))
    v = np.cos(th)[..., None] * d + np.sin(th)[..., None] * (np.cos(ph)[..., None] * e1 + np.sin(ph)[..., None] * e2)
    pts = np.asarray(center) + radius * v
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _near(triangles: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    c = triangles.mean(axis=1)
    return triangles[np.all((c >= lo) & (c <= hi), axis=1)]


def fig8_trajectories(target_mm, pointing_mm, sphere=None, triangles=None, title: str = ""):
    """Target (blue) and achieved pointing (red) trajectories on the cavity surface.

    Parameters
    ----------
    target_mm, pointing_mm : (T, 3) float; non-finite rows are not drawn
    sphere : (center (3,), radius) or None — the part of S under the path is drawn as a wireframe
    triangles : (k, 3, 3) float or None — a mesh cavity; its triangles near the path are drawn
    """
    plt = _plt()
    t, p = np.asarray(target_mm, float), np.asarray(pointing_mm, float)
    ok = np.isfinite(t).all(axis=1)
    fig = plt.figure(figsize=(6.4, 6.0), constrained_layout=True)
    ax = fig.add_subplot(projection="3d")
    if sphere is not None:
        c, r = np.asarray(sphere[0], float), float(sphere[1])
        dirs = (t[ok] - c) / np.linalg.norm(t[ok] - c, axis=1)[:, None]
        ax.plot_wireframe(*_sphere_cap(c, r, dirs), color="0.75", linewidth=0.3, alpha=0.7)
    elif triangles is not None and ok.any():
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        near = _near(np.asarray(triangles, float), t[ok], 0.15 * np.ptp(t[ok], axis=0).max() + 1.0)
        ax.add_collection3d(Poly3DCollection(near, facecolors="0.85", edgecolors="0.7", linewidths=0.2, alpha=0.3))
    ax.plot(*t.T, color="tab:blue", linewidth=1.4, label="target trajectory")
    ax.plot(*p.T, color="tab:red", linewidth=0.9, label="achieved pointing")
    allp = np.concatenate([t, p])
    allp = allp[np.isfinite(allp).all(axis=1)]
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre, half = (lo + hi) / 2, max((hi - lo).max() / 2, 1.0) * 1.1
    for i, name in enumerate("xyz"):
        getattr(ax, f"set_{name}lim")(centre[i] - half, centre[i] + half)
        getattr(ax, f"set_{name}label")(f"{name} (mm)")
    ax.set_box_aspect((1, 1, 1))
    ax.legend(loc="upper left")
    ax.set_title(f"Fig. 8  trajectory on the cavity surface: {title}" if title else "Fig. 8  trajectory")
    return fig


# ----------------------------------------------------------------------------- Fig. 9


def fig9_error(time_s, error_mm, band_mm: float = 10.0, title: str = ""):
    """Absolute tracking error over time with the paper's +-band."""
    plt = _plt()
    t, e = np.asarray(time_s, float), np.asarray(error_mm, float)
    fig, ax = plt.subplots(figsize=(8.0, 3.6), constrained_layout=True)
    ax.axhspan(-band_mm, band_mm, color="tab:green", alpha=0.12, label=f"paper's ±{band_mm:g} mm band")
    for s in (-band_mm, band_mm):
        ax.axhline(s, color="tab:green", linewidth=0.8, linestyle="--")
    ax.plot(t, e, color="tab:red", linewidth=0.9, label="absolute error")
    ax.axhline(np.nanmean(e), color="0.3", linewidth=0.8, linestyle=":", label=f"mean {np.nanmean(e):.2f} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("absolute error (mm)")
    top = max(np.nanmax(e) if np.isfinite(e).any() else 0.0, band_mm) * 1.15
    ax.set_ylim(-band_mm * 1.15, top)
    ax.set_xlim(t[0], t[-1]) if len(t) > 1 else None
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"Fig. 9  absolute tracking error: {title}" if title else "Fig. 9  tracking error")
    return fig


def fig_model_comparison(runs: dict, title: str = ""):
    """Tracking error over time of several runs of one path: ``runs`` is {label: (time_s,
    error_mm, true_error_mm)}; the measured error solid, the simulated robot's true error
    (where finite) dotted in the same colour."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.0, 3.8), constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (label, (t, e, te)) in enumerate(runs.items()):
        t, e, te = (np.asarray(x, float) for x in (t, e, te))
        c = colours[k % len(colours)]
        rms = float(np.sqrt(np.nanmean(e**2)))
        ax.plot(t - t[0], e, color=c, linewidth=0.9, label=f"{label}: RMS {rms:.2f} mm")
        if np.isfinite(te).any():
            ax.plot(t - t[0], te, color=c, linewidth=0.8, linestyle=":")
    ax.set_xlabel("time since tracking start (s)")
    ax.set_ylabel("pointing error (mm)")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    head = "Nominal and calibrated model, open and closed loop (dotted: the robot's true error)"
    ax.set_title(f"{head}: {title}" if title else head, fontsize=9)
    return fig


# ----------------------------------------------------------------------------- studies


def study_plot(table: list[dict], params: list[str], stats: list[str], title: str = ""):
    """One panel per (varied parameter, statistic), three to a row; when several parameters
    vary, the others split each panel's points into labelled series."""
    plt = _plt()
    panels = [(par, st) for par in params for st in stats]
    ncols = min(3, len(panels))
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.0 * nrows), squeeze=False, constrained_layout=True)
    for ax in axes.ravel()[len(panels) :]:
        ax.set_visible(False)
    for ax, (par, st) in zip(axes.ravel(), panels):
        rest = [q for q in params if q != par]
        groups: dict = {}
        for row in table:
            groups.setdefault(tuple(row[q] for q in rest), []).append(row)
        for key, rows in groups.items():
            xs = [r[par] for r in rows]
            ys = np.asarray([np.nan if r.get(st) is None else r[st] for r in rows], float)
            if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
                order = np.argsort(xs)
                xs, ys = list(np.asarray(xs)[order]), ys[order]
            else:
                xs = [str(x) for x in xs]
            label = ", ".join(f"{q}={v}" for q, v in zip(rest, key)) or None
            ax.plot(xs, ys, marker="o", label=label)
        ax.set_xlabel(par)
        ax.set_ylabel(st)
        ax.grid(alpha=0.3)
        if rest:
            ax.legend(fontsize=7)
    fig.suptitle(f"Study {title}" if title else "Study")
    return fig


# ----------------------------------------------------------------------------- Fig. 7 (calibration)


def fig7_calibration(
    measured_mm,
    before_mm,
    after_mm,
    held_out,
    shapes,
    measured_axis=None,
    title: str = "",
):
    """The paper's Fig. 7 made quantitative: the model's tip poses against the measured ones,
    before and after calibration (tracker frame).

    Parameters
    ----------
    measured_mm, before_mm, after_mm : (M, 3) float
        Measured tip positions and the nominal / calibrated model's predictions.
    held_out : (M,) bool
        Points left out of the fit.
    shapes : list of (label, before (L, 3), after (L, 3), measured tip (3,))
        Deformed centre lines of a few points, before and after (left panel).
    measured_axis : (M, 3) float, optional
        Measured tip axes (drawn at the shapes' tips).
    """
    plt = _plt()
    measured_mm, before_mm, after_mm = (np.asarray(a, float) for a in (measured_mm, before_mm, after_mm))
    held_out = np.asarray(held_out, bool)
    fig = plt.figure(figsize=(14.0, 4.6), constrained_layout=True)
    ax = fig.add_subplot(1, 3, 1)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (label, b, a, tip) in enumerate(shapes):
        col = colours[k % len(colours)]
        ax.plot(b[:, 0], b[:, 2], "--", color=col, lw=1.0, alpha=0.6)
        ax.plot(a[:, 0], a[:, 2], "-", color=col, lw=1.6, label=label)
        ax.plot([tip[0]], [tip[2]], "x", color="k", ms=7)
    ax.set_xlabel("x (mm, tracker)")
    ax.set_ylabel("z (mm, tracker)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("centre lines: nominal (dashed), calibrated (solid); x measured tip", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax = fig.add_subplot(1, 3, 2)
    ax.plot(measured_mm[:, 0], measured_mm[:, 1], "o", mfc="none", mec="k", ms=7, label="measured")
    ax.plot(before_mm[:, 0], before_mm[:, 1], ".", color="#c0504d", label="nominal model")
    ax.plot(after_mm[:, 0], after_mm[:, 1], "+", color="#1f6fb4", ms=7, label="calibrated model")
    ax.set_xlabel("x (mm, tracker)")
    ax.set_ylabel("y (mm, tracker)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("tip positions (top view)", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    ax = fig.add_subplot(1, 3, 3)
    eb = np.linalg.norm(before_mm - measured_mm, axis=1)
    ea = np.linalg.norm(after_mm - measured_mm, axis=1)
    i = np.arange(len(eb))
    ax.bar(i - 0.2, eb, 0.4, color="#c0504d", label="nominal")
    ax.bar(i + 0.2, ea, 0.4, color="#1f6fb4", label="calibrated")
    for j in np.flatnonzero(held_out):
        ax.axvspan(j - 0.5, j + 0.5, color="0.9", zorder=0)
    ax.set_yscale("log")
    ax.set_xlabel("probe point (grey: held out)")
    ax.set_ylabel("tip position error (mm)")
    ax.set_title("residual per probe point", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(f"Fig. 7  model against measurement, before and after calibration: {title}" if title else "Fig. 7")
    return fig
