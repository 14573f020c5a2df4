"""Structured hexahedral blocks for the element tests (shared by test_convergence.py and
test_element_ans.py)."""

from __future__ import annotations

import numpy as np


def block_mesh(nx, ny, nz, lx, ly, lz, distort=0.0, seed=0):
    """Structured hexahedra of a box [0,lx] x [0,ly] x [0,lz] (VTK order, z = the long axis);
    ``distort`` moves interior nodes randomly by that fraction of the cell size."""
    x, y, z = np.linspace(0, lx, nx + 1), np.linspace(0, ly, ny + 1), np.linspace(0, lz, nz + 1)
    P = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange(len(P)).reshape(nx + 1, ny + 1, nz + 1)
    cells = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [idx[i, j, k], idx[i + 1, j, k], idx[i + 1, j + 1, k], idx[i, j + 1, k]]
                cells.append(c + [idx[a, b, k + 1] for a, b in ((i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1))])
    if distort:
        rng = np.random.default_rng(seed)
        inner = np.all((P > 1e-9) & (np.array([lx, ly, lz]) - 1e-9 > P), axis=1)
        h = np.array([lx / nx, ly / ny, lz / nz])
        P[inner] += distort * h * rng.uniform(-1, 1, size=(inner.sum(), 3))
    return P, np.array(cells, np.int64)


def quadratic(P, cells):
    """20-node hexahedra (VTK order) from 8-node ones: a node at the middle of every edge
    (straight edges). Returns the points (corners first, then the midsides) and (h, 20) cells."""
    from softnav.fem.solid import HEX_EDGES

    edges = cells[:, HEX_EDGES]  # (h, 12, 2)
    key = np.sort(edges, axis=2).reshape(-1, 2)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    mid = 0.5 * (P[uniq[:, 0]] + P[uniq[:, 1]])
    ids = len(P) + inv.reshape(len(cells), 12)
    return np.vstack([P, mid]), np.hstack([cells, ids]).astype(np.int64)


def grid_hex20(G):
    """20-node hexahedra of a structured point grid G (2a + 1, 2b + 1, 2c + 1, 3): corners at
    even indices, midside nodes where one index is odd (the grid's own, e.g. on true arcs).
    Returns points (the used grid points), cells (h, 20) in VTK order and idx (grid shape)
    the point id of every grid point (-1 where no node)."""
    shape = G.shape[:3]
    odd = np.indices(shape) % 2
    used = odd.sum(0) <= 1
    idx = np.full(shape, -1)
    idx[used] = np.arange(used.sum())
    cells = []
    for i in range(0, shape[0] - 2, 2):
        for j in range(0, shape[1] - 2, 2):
            for k in range(0, shape[2] - 2, 2):
                quad = [(i, j), (i + 2, j), (i + 2, j + 2), (i, j + 2)]
                mids = [(i + 1, j), (i + 2, j + 1), (i + 1, j + 2), (i, j + 1)]
                c = [idx[a, b, k] for a, b in quad] + [idx[a, b, k + 2] for a, b in quad]
                c += [idx[a, b, k] for a, b in mids] + [idx[a, b, k + 2] for a, b in mids]
                c += [idx[a, b, k + 1] for a, b in quad]
                cells.append(c)
    return G[used], np.array(cells, np.int64), idx


def bore_faces(idx):
    """The quad8 faces of the grid's i = 0 side (``grid_hex20``'s idx), right-hand normal
    towards decreasing i (into a bore at i = 0)."""
    faces = []
    for j in range(0, idx.shape[1] - 2, 2):
        for k in range(0, idx.shape[2] - 2, 2):
            a, m, b = idx[0, j], idx[0, j + 1], idx[0, j + 2]
            faces.append([a[k], a[k + 2], b[k + 2], b[k], a[k + 1], m[k + 2], b[k + 1], m[k]])
    return np.array(faces, np.int64)
