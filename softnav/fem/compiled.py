"""Compiled (numba) assembly of the wrap fibres and follower-pressure terms, fused with the
scatter into the global vector and the fixed CSR pattern of the model.

They compute exactly what the readable numpy kernels in :mod:`softnav.fem.kernels`
compute (``fibre_force_stiffness``, ``follower_pressure``; those are the ones verified
against felupe), and are tested against them (tests/verification/test_solid_kernel.py).
Why: the numpy versions plus their ``np.bincount`` scatters cost ~9 ms per assembly on
the paper mesh, as much as the whole compiled solid.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from softnav.fem.kernels import SLACK_STRAIN
from softnav.fem.solid import QUAD8


def assemble_fibres(x, conn, B, EV, pos, r, data, tangent, eps=SLACK_STRAIN):
    """r (ndof,) += fibre forces; data (nnz,) += fibre tangents at pos (p, (3m)^2) if tangent.

    Tension-only fibre points (``kernels.fibre_force_stiffness``): t = sum_a B_a x_a,
    e = |t| - 1, N = EV s(e) with the C1 slack ramp s of width ``eps``
    (``kernels.slack_ramp``), r_a = N B_a n, K_ab = B_a B_b (EV s'(e) n n^T + N/|t| (I - n n^T)).
    x : (n, 3) deformed node positions; conn : (p, m) node ids; B : (p, m); EV : (p,)
    modulus x fibre volume (N mm)."""
    _assemble_fibres(x, conn, B, EV, pos, r, data, tangent, float(eps))


@nb.njit(cache=True)
def _assemble_fibres(x, conn, B, EV, pos, r, data, tangent, eps):  # noqa: PLR0912 - a numba kernel: one fused loop, unrolled by hand
    m = conn.shape[1]
    t = np.empty(3)
    kee = np.empty((3, 3))
    for q in range(conn.shape[0]):
        for i in range(3):
            t[i] = 0.0
        for a in range(m):
            for i in range(3):
                t[i] += B[q, a] * x[conn[q, a], i]
        lam = np.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2])
        for i in range(3):
            t[i] /= lam
        e = lam - 1.0
        # the slack ramp (kernels.slack_ramp): s = 0 | e^2/(2 eps) | e - eps/2
        # (at exactly e = 0, the reference state, the taut tangent: see kernels.slack_ramp)
        if eps <= 0.0:
            s, ds = (e, 1.0) if e >= 0.0 else (0.0, 0.0)
        elif e == 0.0:
            s, ds = 0.0, 1.0
        elif e < 0.0:
            s, ds = 0.0, 0.0
        elif e < eps:
            s, ds = 0.5 * e * e / eps, e / eps
        else:
            s, ds = e - 0.5 * eps, 1.0
        if ds == 0.0:
            continue  # slack: no force, no stiffness
        N = EV[q] * s
        for a in range(m):
            for i in range(3):
                r[3 * conn[q, a] + i] += N * B[q, a] * t[i]
        if not tangent:
            continue
        for i in range(3):
            for j in range(3):
                kee[i, j] = (EV[q] * ds - N / lam) * t[i] * t[j] + (N / lam if i == j else 0.0)
        p = pos[q]
        w = 3 * m
        for a in range(m):
            for b in range(m):
                bab = B[q, a] * B[q, b]
                for i in range(3):
                    for j in range(3):
                        data[p[(3 * a + i) * w + 3 * b + j]] += bab * kee[i, j]


def assemble_pressure(u, X, faces, scale, pos, f_out, data):
    """Follower pressure on the quadrilateral faces (f, m) of the model's cells (normals out
    of the solid), t = -p n da; m = 8: :data:`softnav.fem.solid.QUAD8`, 3 x 3 Gauss points.

    f_out (ndof,) += the load per unit pressure, f_a = -sum_q w_q N_a (x_xi x x_eta); if
    ``pos`` has rows, data (nnz,) -= scale * d f / d x at pos (f, (3m)^2) (the residual is
    r = f_int - p f, so its tangent gets -p df/dx)."""
    if faces.shape[1] != QUAD8.n_nodes:
        raise ValueError(f"faces: expected (f, {QUAD8.n_nodes}) node ids of quad8 faces, got {faces.shape}")
    _assemble_pressure(u, X, faces, scale, pos, f_out, data, _QN, _QDN, QUAD8.weights)


_QN, _QDN = (np.ascontiguousarray(a) for a in QUAD8.shape(QUAD8.points))


@nb.njit(cache=True)
def _assemble_pressure(u, X, faces, scale, pos, f_out, data, Nq, dNq, wq):  # noqa: PLR0912 - a numba kernel: one fused loop, unrolled by hand
    """The face loop of :func:`assemble_pressure`, generic over the face's m nodes and its
    quadrature (Nq (q, m), dNq (q, m, 2), wq (q,))."""
    nq, m = Nq.shape
    xe = np.empty((m, 3))
    Ke = np.empty((3 * m, 3 * m))
    a = np.empty(3)
    b = np.empty(3)
    for f in range(faces.shape[0]):
        for c in range(m):
            for i in range(3):
                xe[c, i] = X[faces[f, c], i] + u[faces[f, c], i]
        Ke[:, :] = 0.0
        for q in range(nq):
            a[:] = 0.0
            b[:] = 0.0
            for c in range(m):
                for i in range(3):
                    a[i] += dNq[q, c, 0] * xe[c, i]
                    b[i] += dNq[q, c, 1] * xe[c, i]
            w = wq[q]
            nda0 = w * (a[1] * b[2] - a[2] * b[1])
            nda1 = w * (a[2] * b[0] - a[0] * b[2])
            nda2 = w * (a[0] * b[1] - a[1] * b[0])
            for c in range(m):
                n3 = 3 * faces[f, c]
                f_out[n3] -= Nq[q, c] * nda0
                f_out[n3 + 1] -= Nq[q, c] * nda1
                f_out[n3 + 2] -= Nq[q, c] * nda2
            if pos.shape[0] == 0:
                continue
            # d(a x b)_i / d x_cj = dxi_c (-skew(b))_ij + deta_c skew(a)_ij
            for c in range(m):
                dxi = w * dNq[q, c, 0]
                deta = w * dNq[q, c, 1]
                for i in range(3):
                    for j in range(3):
                        sb = 0.0
                        sa = 0.0
                        # skew(v)_ij = -eps_ijk v_k
                        if i == 0 and j == 1:
                            sb, sa = -b[2], -a[2]
                        elif i == 0 and j == 2:
                            sb, sa = b[1], a[1]
                        elif i == 1 and j == 0:
                            sb, sa = b[2], a[2]
                        elif i == 1 and j == 2:
                            sb, sa = -b[0], -a[0]
                        elif i == 2 and j == 0:
                            sb, sa = -b[1], -a[1]
                        elif i == 2 and j == 1:
                            sb, sa = b[0], a[0]
                        dn = -dxi * sb + deta * sa
                        for e in range(m):
                            Ke[3 * e + i, 3 * c + j] -= Nq[q, e] * dn
        if pos.shape[0] == 0:
            continue
        p = pos[f]
        nd = 3 * m
        for r in range(nd):
            for k in range(nd):
                data[p[nd * r + k]] -= scale * Ke[r, k]
