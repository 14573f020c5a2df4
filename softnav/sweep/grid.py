"""The pressure grid, the continuation order, and the symmetry copies. Pure functions."""

from __future__ import annotations

import math

import numpy as np

from softnav.config import Config
from softnav.errors import ConfigError


def grid_levels(cfg: Config) -> np.ndarray:
    """Pressure levels (kPa) along each swept axis, ascending, starting at 0.

    Equal steps (the paper's 31) from 0 to ``sweep.upper_kpa`` (default u_max), or the
    explicit ``sweep.levels_kpa``.
    """
    s, umax = cfg.sweep, cfg.robot.u_max_kpa
    if s.levels_kpa is not None:
        lv = np.asarray(s.levels_kpa, float)
        if lv.size < 2 or np.any(np.diff(lv) <= 0):
            raise ConfigError(f"sweep.levels_kpa = {list(s.levels_kpa)}: need at least 2 strictly increasing values")
        if lv[0] != 0.0:
            raise ConfigError(f"sweep.levels_kpa = {list(s.levels_kpa)}: must start at 0 (the rest state)")
    else:
        upper = umax if s.upper_kpa is None else s.upper_kpa
        lv = upper * np.linspace(0.0, 1.0, s.points_per_axis)
    if lv[-1] > umax + 1e-12:
        raise ConfigError(f"sweep: grid reaches {lv[-1]} kPa, above robot.u_max_kpa = {umax}")
    return lv


def grid_pressures(cfg: Config, levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P (n*n, N) kPa, ij (n*n, 2) level indices) of the solved grid, row-major in i;
    ``sweep.common_kpa`` is added to every chamber."""
    chambers = cfg.sweep.chambers
    N = cfg.robot.geometry.n_chambers
    if len(chambers) != 2 or len(set(chambers)) != 2 or not all(0 <= c < N for c in chambers):
        raise ConfigError(f"sweep.chambers = {list(chambers)}: need two different chambers in 0..{N - 1}")
    n = len(levels)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    P = np.zeros((n * n, N))
    P[:, chambers[0]] = levels[ij[:, 0]]
    P[:, chambers[1]] = levels[ij[:, 1]]
    return P + cfg.sweep.common_kpa, ij


def predecessor(i: int, j: int) -> tuple[int, int] | None:
    """The continuation order: the spine (i, 0) grows from (i-1, 0); each row (i, j>0)
    grows from (i, j-1). Rows are independent chains, so they run concurrently."""
    if j > 0:
        return (i, j - 1)
    if i > 0:
        return (i - 1, 0)
    return None


def alternate(i: int, j: int) -> tuple[int, int] | None:
    """The other converged neighbour used on retry: the point below in the previous row."""
    if j > 0 and i > 0:
        return (i - 1, j)
    if j == 0 and i > 0:
        return None
    return None


def rotation_z(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about the z axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def symmetry_copies(P: np.ndarray, n_chambers: int) -> list[tuple[int, int]]:
    """(source row, rotation steps k) of the derived samples: each solved sample rotated by
    k * 360/N deg (chamber c's pressure moves to chamber c + k), skipping copies whose
    pressure vector already occurs (solved, or an earlier copy)."""
    seen = {tuple(p) for p in P}
    out = []
    for k in range(1, n_chambers):
        for m, p in enumerate(P):
            q = tuple(np.roll(p, k))
            if q not in seen:
                seen.add(q)
                out.append((m, k))
    return out


def mirror_chambers(n_chambers: int, chambers) -> np.ndarray:
    """Chamber permutation of the mirror that swaps the two swept chambers: the reflection
    across the vertical plane at azimuth pi (c0 + c1) / N (chamber k sits at 2 pi k / N) takes
    chamber k to chamber (c0 + c1 - k) mod N (N = 3, chambers (0, 1): 0 <-> 1, 2 -> 2)."""
    c0, c1 = int(chambers[0]), int(chambers[1])
    return np.array([(c0 + c1 - k) % n_chambers for k in range(n_chambers)])


def mirror_matrix(n_chambers: int, chambers) -> np.ndarray:
    """The reflection (3, 3) across the vertical plane bisecting the swept chambers."""
    phi = math.pi * (int(chambers[0]) + int(chambers[1])) / n_chambers
    c, s = math.cos(2.0 * phi), math.sin(2.0 * phi)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, 1.0]])


def mirror_sources(ij: np.ndarray) -> dict[int, int]:
    """{grid row (i, j) with j > i: the row (j, i) it mirrors}. The swept pair's mirror maps
    the pressures (a, b) to (b, a), so only the triangle j <= i is solved."""
    index = {(int(a), int(b)): m for m, (a, b) in enumerate(ij)}
    return {m: index[(int(b), int(a))] for m, (a, b) in enumerate(ij) if b > a}


def node_map(points: np.ndarray, T: np.ndarray) -> np.ndarray | None:
    """perm with points[perm[a]] = T^-1 points[a], i.e. node a of the transformed mesh is
    the image T x of node perm[a]; None if the node set is not invariant under T (to 1e-9 of
    the mesh size)."""
    from scipy.spatial import cKDTree

    scale = float(np.ptp(points, axis=0).max()) or 1.0
    d, perm = cKDTree(points).query(points @ np.linalg.inv(T).T)
    if d.max() > 1e-9 * scale:
        return None
    return np.asarray(perm, dtype=np.int64)


def mesh_invariant(mesh, T: np.ndarray) -> bool:
    """The mesh (nodes, hexahedra, wrap faces with their densities, clamped and tip nodes) maps onto
    itself under T: the condition for a copy of a solved sample to be exact."""
    perm = node_map(np.asarray(mesh.points, float), T)
    if perm is None:
        return False
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))  # node a goes to node inv[a]
    hexes = {tuple(sorted(h)) for h in np.asarray(mesh.hexes).tolist()}
    if any(tuple(sorted(inv[h])) not in hexes for h in np.asarray(mesh.hexes).tolist()):
        return False
    density = np.round(np.asarray(mesh.wrap_density_mm, float), 12)
    faces = np.asarray(mesh.wrap_faces).tolist()
    wrap = {(tuple(sorted(f)), a) for f, a in zip(faces, density)}
    if any((tuple(sorted(inv[f])), a) not in wrap for f, a in zip(faces, density)):
        return False
    return all(set(inv[np.asarray(nodes)].tolist()) == set(np.asarray(nodes).tolist())
               for nodes in (mesh.base_nodes, mesh.tip_nodes))  # fmt: skip


def mirror_sample(row: dict, M: np.ndarray, perm: np.ndarray) -> dict:
    """A solved sample seen in the mirror M (chamber k's pressure moves to chamber perm[k]).

    The mirrored state is x' = M x(perm) at the pressures q_k = p_perm[k]: tip M x, axis M a,
    rotation M R M (the Kabsch fit of a mirrored tip face; a proper rotation again), and
    d x'/d q_m = M d x/d p_perm[m]."""
    out = dict(row)
    out["pressure_kpa"] = row["pressure_kpa"][perm]
    out["chamber_volume_mm3"] = row["chamber_volume_mm3"][perm]
    out["tip_position_mm"] = M @ row["tip_position_mm"]
    out["tip_axis"] = M @ row["tip_axis"]
    out["tip_rotation"] = M @ row["tip_rotation"] @ M
    out["dpos_du"] = (M @ row["dpos_du"])[:, perm]
    out["daxis_du"] = (M @ row["daxis_du"])[:, perm]
    for key in ("dpos_df", "daxis_df"):  # the tip compliance: the mirrored force M f moves M dx
        if key in row:
            out[key] = M @ row[key] @ M
    ax = out["tip_axis"]
    out["steering_deg"] = math.degrees(math.atan2(ax[1], ax[0])) if math.hypot(ax[0], ax[1]) > 1e-12 else 0.0
    return out


def rotate_sample(row: dict, k: int, n_chambers: int) -> dict:
    """A solved sample rotated by k sectors (exact by the mesh's N-fold symmetry)."""
    R = rotation_z(2.0 * math.pi * k / n_chambers)
    out = dict(row)
    out["pressure_kpa"] = np.roll(row["pressure_kpa"], k)
    out["chamber_volume_mm3"] = np.roll(row["chamber_volume_mm3"], k)
    out["tip_position_mm"] = R @ row["tip_position_mm"]
    out["tip_axis"] = R @ row["tip_axis"]
    out["tip_rotation"] = R @ row["tip_rotation"]
    # d(R x)/d(u_{c+k}) of the rotated robot = R dx/du_c of the solved one
    out["dpos_du"] = np.roll(R @ row["dpos_du"], k, axis=1)
    out["daxis_du"] = np.roll(R @ row["daxis_du"], k, axis=1)
    for key in ("dpos_df", "daxis_df"):  # the tip compliance: the rotated force R f moves R dx
        if key in row:
            out[key] = R @ row[key] @ R.T
    ax = out["tip_axis"]
    out["steering_deg"] = math.degrees(math.atan2(ax[1], ax[0])) if math.hypot(ax[0], ax[1]) > 1e-12 else 0.0
    return out
