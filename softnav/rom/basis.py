"""The rotational symmetry of the snapshots.

Symmetry: the robot (mesh, clamp, fibres, gravity along the axis) is invariant under the
rotation R_k by k * 360/N deg about its axis, which maps chamber c to chamber c + k (the
sweep's symmetry copies, ``softnav.sweep.grid.rotate_sample``). So the solution at the
rotated pressures is the rotated field, u'(R_k X) = R_k u(X), exactly: node i moves to the
node j with X_j = R_k X_i (:func:`rotation_maps`, found once by a KD-tree). The sweep stores
the fields of its solved (a, b, 0) samples only; the rotated copies are added here.
"""

from __future__ import annotations

import math

import numpy as np

from softnav.sweep.grid import rotation_z


def rotation_maps(points: np.ndarray, n_chambers: int, tol_rel: float = 1e-7) -> list[np.ndarray] | None:
    """For k = 0..N-1 the node map perm_k (n,) with X[perm_k[i]] = R_k X[i], or None when
    the mesh is not N-fold symmetric (to tol_rel of its size)."""
    from scipy.spatial import cKDTree

    X = np.asarray(points, float)
    tree = cKDTree(X)
    tol = tol_rel * float(np.ptp(X, axis=0).max())
    maps = [np.arange(len(X))]
    for k in range(1, n_chambers):
        R = rotation_z(2.0 * math.pi * k / n_chambers)
        d, j = tree.query(X @ R.T)
        if np.max(d) > tol or len(np.unique(j)) != len(X):
            return None
        maps.append(j)
    return maps


def rotate_field(u: np.ndarray, perm: np.ndarray, k: int, n_chambers: int) -> np.ndarray:
    """The displacement field (n, 3) of the robot rotated by k sectors."""
    R = rotation_z(2.0 * math.pi * k / n_chambers)
    out = np.empty_like(u)
    out[perm] = u @ R.T
    return out


def cell_maps(conn: np.ndarray, node_maps) -> list[np.ndarray]:
    """For each rotation k the cell map c_k (E,): cell e's nodes rotated by k sectors are
    cell c_k[e]'s."""
    lookup = {frozenset(map(int, c)): e for e, c in enumerate(conn)}
    out = []
    for perm in node_maps:
        out.append(np.array([lookup[frozenset(map(int, perm[c]))] for c in conn], np.int64))
    return out
