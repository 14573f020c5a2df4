"""The solid: Q1/P0 mean-dilatation hexahedra with an isochoric Neo-Hooke material.

Formulation (and why it is written here rather than taken from felupe)
----------------------------------------------------------------------
The element is the three-field Hu-Washizu hexahedron (u trilinear; pressure p and
dilatation J_bar constant per cell) of Simo, Taylor & Pister (1985), CMAME 51, the
formulation of felupe's ``SolidBodyNearlyIncompressible`` and the analogue of Abaqus
C3D8H used by the paper:

    Pi(u, p, J_bar) = sum_e [ int W_iso(F) dV + V_e U(J_bar) + p int (J - J_bar) dV ],
    W_iso = mu/2 (J^(-2/3) tr(F^T F) - 3),  U = K/2 (J_bar - 1)^2.

Stationarity in p and J_bar gives, per cell, J_bar = v_e / V_e (v_e = int J dV) and
p = U'(J_bar). Substituting them *exactly* leaves a potential of u alone,

    Pi(u) = sum_e [ int W_iso(F) dV + V_e U(v_e / V_e) ],

whose gradient is the residual below (felupe's condensed residual is the same). In the
tangent, the geometric term uses cell pressures carried by the Newton iteration
(``assemble_residual_tangent``), as felupe's condensed mixed Newton does; with the
consistent p_bar it is the exact Hessian. Both implementations give the same residual and
tangent at the same state and the same equilibria (tests/verification/test_solid_kernel.py).
Why it is written here: fused with the scatter into a fixed CSR pattern and compiled,
it costs 7.7 ms per residual + tangent on the paper mesh against 45-60 ms for felupe's
general form assembly, which was most of the sweep's cost (``benchmarks/bench_solve.py``).

Quadrature: 2 x 2 x 2 Gauss points (as felupe's RegionHexahedron). Units mm, N, MPa.

Residual and tangent per element, with h_a = F^-T dN_a/dX and f_a = F dN_a/dX:

    r_ai  = sum_q dV [ mu J^(-2/3) (f_a - I1/3 h_a)_i ] + p_bar g_ai,
    g_ai  = sum_q dV J h_ai                         (= d v_e / d u_ai),  p_bar = K (v/V - 1)
    K_aibk = sum_q dV [ mu J^(-2/3) (dN_a . dN_b) d_ik
                        - 2/3 mu J^(-2/3) (h_ai f_bk + f_ai h_bk)
                        + (2/9 mu J^(-2/3) I1 + p_bar J) h_ai h_bk
                        + (1/3 mu J^(-2/3) I1 - p_bar J) h_bi h_ak ]  + K / V g_ai g_bk.
"""

from __future__ import annotations

import numpy as np

#: VTK / felupe hexahedron corner coordinates in the reference cube.
HEX_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float
)
_G = 1 / np.sqrt(3.0)


def hex_gradients(X: np.ndarray):
    """Reference shape-function gradients and volume weights at the 8 Gauss points.

    X : (h, 8, 3) reference node coordinates. Returns dNdX (h, 8q, 8a, 3) and dV (h, 8q),
    dV = det(dX/dxi) * weight (weights 1). Raises ValueError for an inverted cell.
    """
    q = HEX_CORNERS * _G
    c = HEX_CORNERS
    # dN_a/dxi_j at each point q: (q, a, j)
    one = 1 + q[:, None, :] * c[None, :, :]  # (q, a, 3)
    dxi = np.empty((8, 8, 3))
    dxi[..., 0] = 0.125 * c[None, :, 0] * one[..., 1] * one[..., 2]
    dxi[..., 1] = 0.125 * c[None, :, 1] * one[..., 0] * one[..., 2]
    dxi[..., 2] = 0.125 * c[None, :, 2] * one[..., 0] * one[..., 1]
    Jac = np.einsum("hai,qaj->hqij", X, dxi)  # dX_i/dxi_j
    det = np.linalg.det(Jac)
    if np.any(det <= 0):
        raise ValueError("a hexahedron is inverted or degenerate (det J <= 0)")
    inv = np.linalg.inv(Jac)  # dxi_j/dX_i, (h, q, j, i)
    dNdX = np.einsum("qaj,hqji->hqai", dxi, inv)
    return np.ascontiguousarray(dNdX), det


def _det_cof(F):
    """det F and F^-T for (..., 3, 3) arrays (explicit cofactors: faster than linalg)."""
    a, b, c = F[..., 0, 0], F[..., 0, 1], F[..., 0, 2]
    d, e, f = F[..., 1, 0], F[..., 1, 1], F[..., 1, 2]
    g, h, i = F[..., 2, 0], F[..., 2, 1], F[..., 2, 2]
    C = np.empty_like(F)
    C[..., 0, 0] = e * i - f * h
    C[..., 0, 1] = f * g - d * i
    C[..., 0, 2] = d * h - e * g
    C[..., 1, 0] = c * h - b * i
    C[..., 1, 1] = a * i - c * g
    C[..., 1, 2] = b * g - a * h
    C[..., 2, 0] = b * f - c * e
    C[..., 2, 1] = c * d - a * f
    C[..., 2, 2] = a * e - b * d
    J = a * C[..., 0, 0] + b * C[..., 0, 1] + c * C[..., 0, 2]
    return J, C / J[..., None, None]


def _dot_last(A, dN):
    """(h, q, 3, 3) A and (h, q, 8, 3) dN -> (h, q, 8, 3) with out[..., a, i] = A_iJ dN_aJ."""
    out = dN[..., :, 0:1] * A[..., None, :, 0]
    out += dN[..., :, 1:2] * A[..., None, :, 1]
    out += dN[..., :, 2:3] * A[..., None, :, 2]
    return out


def q1p0_neo_hooke(dNdX, dV, ue, mu: float, bulk: float, tangent: bool = True, p_geo=None):
    """Element residuals and tangents of the mean-dilatation Neo-Hooke hexahedron.

    dNdX (h, q, 8, 3), dV (h, q) from :func:`hex_gradients`; ue (h, 8, 3) nodal
    displacements. Returns r (h, 24), K (h, 24, 24) or None, and the strain energy (float).
    ``p_geo`` (h,): the cell pressures of the geometric term of K (default the consistent
    p_bar = K (v/V - 1), which makes K the exact Hessian; see ``assemble_residual_tangent``).
    A cell with J <= 0 at some point makes the outputs non-finite (the caller cuts back).
    """
    nh = len(ue)
    # F_iJ = d_iJ + sum_a u_ai dN_aJ: one (3 x 8) @ (8 x 24) product per cell
    F = np.matmul(ue.transpose(0, 2, 1), dNdX.transpose(0, 2, 1, 3).reshape(nh, 8, 24))
    F = F.reshape(nh, 3, 8, 3).transpose(0, 2, 1, 3).copy()
    F[..., 0, 0] += 1.0
    F[..., 1, 1] += 1.0
    F[..., 2, 2] += 1.0
    J, H = _det_cof(F)  # H = F^-T
    I1 = np.einsum("hqiJ,hqiJ->hq", F, F)
    J23 = J ** (2.0 / 3.0)  # NaN for an inverted point: the caller cuts back
    w = dV * (mu / J23)  # dV mu J^(-2/3)
    V = dV.sum(1)
    v = (J * dV).sum(1)
    pbar = bulk * (v / V - 1.0)  # (h,)
    hN = _dot_last(H, dNdX)  # h_a = F^-T dN_a
    fN = _dot_last(F, dNdX)  # f_a = F dN_a
    hv = hN.reshape(nh, 8, 24)  # (h, q, (a, i))
    fv = fN.reshape(nh, 8, 24)
    Jw = dV * J
    r = np.matmul(w[:, None, :], fv)[:, 0] - np.matmul((w * I1 / 3.0)[:, None, :], hv)[:, 0]
    g = np.matmul(Jw[:, None, :], hv)[:, 0]  # (h, 24) = d v_e / d u
    r += pbar[:, None] * g
    energy = float(np.sum(0.5 * w * (I1 - 3 * J23)) + np.sum(V * 0.5 * bulk * (v / V - 1) ** 2))
    if not tangent:
        return r, None, energy
    c1 = (-2.0 / 3.0) * w
    pJ = (pbar if p_geo is None else np.asarray(p_geo))[:, None] * Jw
    c2 = (2.0 / 9.0) * w * I1 + pJ
    c3 = (1.0 / 3.0) * w * I1 - pJ
    # c1 (h f^T + f h^T) + c2 h h^T = sum_q L^T R with L = [c2 h + c1 f, c1 h], R = [h, f]
    L = np.concatenate([hv * c2[..., None] + fv * c1[..., None], hv * c1[..., None]], axis=1)
    R = np.concatenate([hv, fv], axis=1)
    K = np.matmul(L.transpose(0, 2, 1), R)  # (h, 24, 24)
    K5 = K.reshape(nh, 8, 3, 8, 3)
    # swap term c3 h_bi h_ak = S[(a,k),(b,i)] with S = sum_q c3 h h^T
    S = np.matmul((hv * c3[..., None]).transpose(0, 2, 1), hv).reshape(nh, 8, 3, 8, 3)
    K5 += S.transpose(0, 1, 4, 3, 2)
    # isotropic term mu J^(-2/3) (dN_a . dN_b) d_ik
    D = dNdX.transpose(0, 2, 1, 3).reshape(nh, 8, 24)  # (h, a, (q, J))
    GG = np.matmul(D * np.repeat(w, 3, axis=1)[:, None, :], D.transpose(0, 2, 1))
    for i in range(3):
        K5[:, :, i, :, i] += GG
    K += (bulk / V)[:, None, None] * g[:, :, None] * g[:, None, :]
    return r, K, energy


# --------------------------------------------------------------------------------------
# Compiled assembly (numba): the same element as q1p0_neo_hooke, fused with the scatter
# into the global vector / the CSR data of a fixed pattern. q1p0_neo_hooke stays the
# readable reference the compiled kernels are tested against.
import numba as _nb  # noqa: E402


@_nb.njit(cache=True, fastmath=False)
def _cell_kinematics(ue, dN, dV, F, J):
    """F (8, 3, 3) and J (8,) at the Gauss points of one cell; returns (v, V)."""
    v = 0.0
    V = 0.0
    for q in range(8):
        for i in range(3):
            for jj in range(3):
                s = 1.0 if i == jj else 0.0
                for a in range(8):
                    s += ue[a, i] * dN[q, a, jj]
                F[q, i, jj] = s
        f = F[q]
        c00 = f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1]
        c01 = f[1, 2] * f[2, 0] - f[1, 0] * f[2, 2]
        c02 = f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]
        J[q] = f[0, 0] * c00 + f[0, 1] * c01 + f[0, 2] * c02
        v += J[q] * dV[q]
        V += dV[q]
    return v, V


@_nb.njit(cache=True, fastmath=False)
def _cell_point(f, Jq, dNq, hq, fq):
    """h_a = F^-T dN_a and f_a = F dN_a at one point; returns I1."""
    H = np.empty((3, 3))
    H[0, 0] = f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1]
    H[0, 1] = f[1, 2] * f[2, 0] - f[1, 0] * f[2, 2]
    H[0, 2] = f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]
    H[1, 0] = f[0, 2] * f[2, 1] - f[0, 1] * f[2, 2]
    H[1, 1] = f[0, 0] * f[2, 2] - f[0, 2] * f[2, 0]
    H[1, 2] = f[0, 1] * f[2, 0] - f[0, 0] * f[2, 1]
    H[2, 0] = f[0, 1] * f[1, 2] - f[0, 2] * f[1, 1]
    H[2, 1] = f[0, 2] * f[1, 0] - f[0, 0] * f[1, 2]
    H[2, 2] = f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]
    I1 = 0.0
    for i in range(3):
        for jj in range(3):
            H[i, jj] /= Jq
            I1 += f[i, jj] * f[i, jj]
    for a in range(8):
        for i in range(3):
            sh = 0.0
            sf = 0.0
            for jj in range(3):
                sh += H[i, jj] * dNq[a, jj]
                sf += f[i, jj] * dNq[a, jj]
            hq[a, i] = sh
            fq[a, i] = sf
    return I1


def assemble_residual(conn, dNdX, dV, u, mu, bulk, r, v_out, g_out):
    """r (ndof,) += internal forces of all cells; v_out (h,) the deformed cell volumes and
    g_out (h, 24) their gradients d v / d u (for the linearised pressure update). Returns
    the strain energy."""
    return _assemble(conn, dNdX, dV, u, mu, bulk, v_out, _NO_POS, r, _NO_DATA, v_out, g_out, False)


_NO_POS = np.zeros((0, 576), np.int64)
_NO_DATA = np.zeros(0)


def assemble_residual_tangent(conn, dNdX, dV, u, mu, bulk, p_geo, pos, r, data, v_out, g_out):
    """As ``assemble_residual``, and data (nnz,) += cell tangents at positions pos (h, 576)
    (row-major (24 x 24) cell matrices, dofs 3 * node + i).

    The geometric term p d2J/dFdF of the tangent uses the cell pressures ``p_geo`` (h,):
    the mixed (u, p, J_bar) Newton iteration carries p as an unknown updated by the
    *linearised* volume change, p_(k+1) = K ((v_k + g_k . du_k) / V - 1) (felupe's
    SolidBodyNearlyIncompressible does the same), instead of the nonlinear p_bar(u), whose
    O(|du|^2) volume error is amplified by K/mu = 500. With p_geo = p_bar(u) K is the exact
    Hessian of the reduced potential; both agree at equilibrium. Measured on the paper
    robot from rest to [30,10,0], [55,0,0], [20,20,0] kPa: 102 / 201 / 87 Newton
    iterations with the carried p against 171 / 349 / 140 (and 2-2.5x the cut-back
    increments) with p_bar; with continuation on the sweep grid 3.5 against 3.7 per
    point. Returns the strain energy."""
    return _assemble(conn, dNdX, dV, u, mu, bulk, p_geo, pos, r, data, v_out, g_out, True)


@_nb.njit(cache=True, fastmath=False)
def _assemble(conn, dNdX, dV, u, mu, bulk, p_geo, pos, r, data, v_out, g_out, tangent):
    """The element loop of both assemblies (``tangent``: also the cell tangents)."""
    F = np.empty((8, 3, 3))
    J = np.empty(8)
    ue = np.empty((8, 3))
    hq = np.empty((8, 3))
    fq = np.empty((8, 3))
    g = np.empty((8, 3))
    Ke = np.empty((24, 24))
    energy = 0.0
    for e in range(conn.shape[0]):
        for a in range(8):
            for i in range(3):
                ue[a, i] = u[conn[e, a], i]
        v, V = _cell_kinematics(ue, dNdX[e], dV[e], F, J)
        v_out[e] = v
        pbar = bulk * (v / V - 1.0)
        energy += 0.5 * bulk * V * (v / V - 1.0) ** 2
        if tangent:
            Ke[:, :] = 0.0
        g[:, :] = 0.0
        for q in range(8):
            dNq = dNdX[e, q]
            I1 = _cell_point(F[q], J[q], dNq, hq, fq)
            J23 = J[q] ** (2.0 / 3.0)
            w = dV[e, q] * mu / J23
            energy += 0.5 * w * (I1 - 3.0 * J23)
            cp = pbar * J[q] * dV[e, q] - w * I1 / 3.0
            pJ = p_geo[e] * J[q] * dV[e, q]
            c1 = -2.0 / 3.0 * w
            c2 = 2.0 / 9.0 * w * I1 + pJ
            c3 = w * I1 / 3.0 - pJ
            for a in range(8):
                n = 3 * conn[e, a]
                for i in range(3):
                    r[n + i] += w * fq[a, i] + cp * hq[a, i]
                    g[a, i] += J[q] * dV[e, q] * hq[a, i]
            if not tangent:
                continue
            for a in range(8):
                for b in range(a, 8):
                    s = w * (dNq[a, 0] * dNq[b, 0] + dNq[a, 1] * dNq[b, 1] + dNq[a, 2] * dNq[b, 2])
                    for i in range(3):
                        hai = hq[a, i]
                        fai = fq[a, i]
                        for k in range(3):
                            val = c1 * (hai * fq[b, k] + fai * hq[b, k]) + c2 * hai * hq[b, k] + c3 * hq[b, i] * hq[a, k]
                            if i == k:
                                val += s
                            Ke[3 * a + i, 3 * b + k] += val
        for a in range(8):
            for i in range(3):
                g_out[e, 3 * a + i] = g[a, i]
        if not tangent:
            continue
        kv = bulk / V
        for a in range(8):
            for i in range(3):
                for b in range(a, 8):
                    for k in range(3):
                        Ke[3 * a + i, 3 * b + k] += kv * g[a, i] * g[b, k]
        # mirror the upper block triangle (the cell tangent is symmetric)
        for a in range(8):
            for b in range(a + 1, 8):
                for i in range(3):
                    for k in range(3):
                        Ke[3 * b + k, 3 * a + i] = Ke[3 * a + i, 3 * b + k]
        pe = pos[e]
        for m in range(24):
            for n in range(24):
                data[pe[24 * m + n]] += Ke[m, n]
    return energy
