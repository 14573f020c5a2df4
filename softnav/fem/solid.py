"""The solid: Q1/P0 mean-dilatation hexahedra with isochoric hyperelastic laws.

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

Isochoric laws (Neo-Hooke, Mooney-Rivlin, Yeoh)
-----------------------------------------------
W_iso = psi(I1_bar, I2_bar) with I1_bar = J^(-2/3) I1, I2_bar = J^(-4/3) I2 (felupe's
``neo_hooke``, ``mooney_rivlin``, ``yeoh`` are the same functions), the volumetric part
and the mixed formulation unchanged:

    neo_hooke:      psi = C10 (I1_bar - 3)                       (mu = 2 C10)
    mooney_rivlin:  psi = C10 (I1_bar - 3) + C01 (I2_bar - 3)    (mu = 2 (C10 + C01))
    yeoh:           psi = C10 x + C20 x^2 + C30 x^3, x = I1_bar - 3   (mu = 2 C10)

A law is a law id (``NEO_HOOKE``, ``MOONEY_RIVLIN``, ``YEOH``) and a float64 parameter
array ``c = (C10, C01, C20, C30)`` in MPa (:class:`Law`, built by :func:`law_from_config`).
The law functions are numba functions of one signature, callable from other compiled
kernels (e.g. an alternative element) and, through ``.py_func``, on numpy arrays:

    psi, W1, W2, W11, W12, W22 = neo_hooke(c, I1_bar, I2_bar)      # or mooney_rivlin, yeoh
    psi, W1, W2, W11, W12, W22 = isochoric(law_id, c, I1_bar, I2_bar)  # dispatch by id

(W1 = dpsi/dI1_bar, W2 = dpsi/dI2_bar, W11, W12, W22 the second derivatives). With
d1_a = d I1_bar / dF . dN_a = J^(-2/3) (2 f_a - 2/3 I1 h_a) and
d2_a = d I2_bar / dF . dN_a = J^(-4/3) (2 I1 f_a - 2 b_a - 4/3 I2 h_a), b_a = F F^T f_a,
I2 = (I1^2 - tr(B^2)) / 2, the element terms of a general law are

    r_ai   = sum_q dV [ W1 d1_ai + W2 d2_ai ] + p_bar g_ai,
    K_aibk = sum_q dV [ W1 d2I1_aibk + W2 d2I2_aibk + W11 d1_ai d1_bk
                        + W12 (d1_ai d2_bk + d2_ai d1_bk) + W22 d2_ai d2_bk ] + (p and K terms as above),
    d2I1_aibk = J^(-2/3) [ 2 (dN_a.dN_b) d_ik - 4/3 (h_ai f_bk + f_ai h_bk)
                           + 4/9 I1 h_ai h_bk + 2/3 I1 h_bi h_ak ],
    d2I2_aibk = J^(-4/3) [ 4 f_ai f_bk + 2 (I1 dN_a.dN_b - f_a.f_b) d_ik - 2 f_bi f_ak
                           - 2 B_ik dN_a.dN_b - 8/3 I1 (h_ai f_bk + f_ai h_bk)
                           + 8/3 (h_ai b_bk + b_ai h_bk) + I2 (16/9 h_ai h_bk + 4/3 h_bi h_ak) ].

:func:`q1p0_hyperelastic` writes these out in numpy (the reference of every law;
:func:`q1p0_neo_hooke` stays the Neo-Hooke one). The compiled loop keeps its Neo-Hooke
branch exactly as it was (same operations, same speed); Yeoh folds W11 d1 d1^T into the
same terms plus one f f^T term; Mooney-Rivlin (and any law with W2 != 0) takes the full
expression. Verified per law against finite differences, felupe's law of the same name
and the uniaxial closed forms in tests/verification/test_materials.py.

Residual and tangent per element, with h_a = F^-T dN_a/dX and f_a = F dN_a/dX:

    r_ai  = sum_q dV [ mu J^(-2/3) (f_a - I1/3 h_a)_i ] + p_bar g_ai,
    g_ai  = sum_q dV J h_ai                         (= d v_e / d u_ai),  p_bar = K (v/V - 1)
    K_aibk = sum_q dV [ mu J^(-2/3) (dN_a . dN_b) d_ik
                        - 2/3 mu J^(-2/3) (h_ai f_bk + f_ai h_bk)
                        + (2/9 mu J^(-2/3) I1 + p_bar J) h_ai h_bk
                        + (1/3 mu J^(-2/3) I1 - p_bar J) h_bi h_ak ]  + K / V g_ai g_bk.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as _nb
import numpy as np

#: VTK / felupe hexahedron corner coordinates in the reference cube.
HEX_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float
)
_G = 1 / np.sqrt(3.0)

# --------------------------------------------------------------------------------------
# Isochoric laws psi(I1_bar, I2_bar): numba functions of one signature,
#   (c (4,) float64 = (C10, C01, C20, C30) MPa, I1_bar, I2_bar) -> (psi, W1, W2, W11, W12, W22),
# scalar in compiled code, elementwise on arrays through ``.py_func``.
#: law ids of the compiled kernel
NEO_HOOKE, MOONEY_RIVLIN, YEOH = 0, 1, 2
LAW_IDS = {"neo_hooke": NEO_HOOKE, "mooney_rivlin": MOONEY_RIVLIN, "yeoh": YEOH}


@_nb.njit(cache=True)
def neo_hooke(c, I1, I2):
    """psi = C10 (I1_bar - 3); returns (psi, dpsi/dI1, dpsi/dI2, d2/dI1^2, d2/dI1dI2, d2/dI2^2)."""
    return c[0] * (I1 - 3.0), c[0] + 0.0 * I1, 0.0 * I1, 0.0 * I1, 0.0 * I1, 0.0 * I1


@_nb.njit(cache=True)
def mooney_rivlin(c, I1, I2):
    """psi = C10 (I1_bar - 3) + C01 (I2_bar - 3); same returns as :func:`neo_hooke`."""
    return (c[0] * (I1 - 3.0) + c[1] * (I2 - 3.0), c[0] + 0.0 * I1, c[1] + 0.0 * I1, 0.0 * I1, 0.0 * I1, 0.0 * I1)


@_nb.njit(cache=True)
def yeoh(c, I1, I2):
    """psi = C10 x + C20 x^2 + C30 x^3, x = I1_bar - 3; same returns as :func:`neo_hooke`."""
    x = I1 - 3.0
    return (
        x * (c[0] + x * (c[2] + x * c[3])),
        c[0] + x * (2.0 * c[2] + 3.0 * x * c[3]),
        0.0 * I1,
        2.0 * c[2] + 6.0 * x * c[3],
        0.0 * I1,
        0.0 * I1,
    )


@_nb.njit(cache=True)
def isochoric(law, c, I1, I2):
    """The law ``law`` (NEO_HOOKE, MOONEY_RIVLIN, YEOH) at (I1_bar, I2_bar)."""
    if law == YEOH:
        return yeoh(c, I1, I2)
    if law == MOONEY_RIVLIN:
        return mooney_rivlin(c, I1, I2)
    return neo_hooke(c, I1, I2)


_LAW_FUNCS = {NEO_HOOKE: neo_hooke, MOONEY_RIVLIN: mooney_rivlin, YEOH: yeoh}


class Law(NamedTuple):
    """An isochoric law for the kernels: ``id`` (NEO_HOOKE, MOONEY_RIVLIN, YEOH) and
    ``params`` (4,) float64 = (C10, C01, C20, C30) in MPa."""

    id: int
    params: np.ndarray

    @property
    def initial_shear_modulus(self) -> float:
        """mu0 = 2 (C10 + C01) (MPa), the small-strain shear modulus of every law here."""
        return 2.0 * float(self.params[0] + self.params[1])


def make_law(name: str, c10: float, c01: float = 0.0, c20: float = 0.0, c30: float = 0.0) -> Law:
    """A :class:`Law` by name ('neo_hooke', 'mooney_rivlin', 'yeoh') and constants (MPa)."""
    return Law(LAW_IDS[name], np.array([c10, c01, c20, c30], dtype=np.float64))


def neo_hooke_law(mu: float) -> Law:
    """Neo-Hooke of shear modulus mu: C10 = mu / 2 (2 * (mu / 2) == mu exactly)."""
    return make_law("neo_hooke", 0.5 * float(mu))


def law_from_config(material) -> Law:
    """The :class:`Law` of a :class:`softnav.config.Material` (``law`` and its constants)."""
    if material.law == "neo_hooke":
        return neo_hooke_law(material.shear_modulus_mpa)
    return make_law(
        material.law, material.c10_mpa, material.c01_mpa or 0.0, material.c20_mpa or 0.0, material.c30_mpa or 0.0
    )


def _law_args(mat) -> tuple[int, np.ndarray]:
    """(law id, params) of a :class:`Law`, or of a float: the Neo-Hooke shear modulus."""
    if isinstance(mat, Law):
        return int(mat.id), np.ascontiguousarray(mat.params, dtype=np.float64)
    law = neo_hooke_law(mat)
    return law.id, law.params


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


def q1p0_hyperelastic(dNdX, dV, ue, law: Law, bulk: float, tangent: bool = True, p_geo=None):
    """Element residuals and tangents of the mean-dilatation hexahedron with any isochoric
    law (the numpy reference of the compiled kernels; the formulas of the module docstring
    written out term by term, no folding). Arguments and returns as :func:`q1p0_neo_hooke`,
    with ``law`` a :class:`Law` (or a float: the Neo-Hooke shear modulus)."""
    law_id, c = _law_args(law)
    fun = _LAW_FUNCS[law_id].py_func
    nh = len(ue)
    F = np.einsum("hai,hqaJ->hqiJ", ue, dNdX)
    F[..., 0, 0] += 1.0
    F[..., 1, 1] += 1.0
    F[..., 2, 2] += 1.0
    J, H = _det_cof(F)
    I1 = np.einsum("hqiJ,hqiJ->hq", F, F)
    B = np.einsum("hqiJ,hqkJ->hqik", F, F)
    I2 = 0.5 * (I1**2 - np.einsum("hqik,hqik->hq", B, B))
    J23 = J ** (2.0 / 3.0)
    J43 = J23**2
    psi, W1, W2, W11, W12, W22 = (np.broadcast_to(np.asarray(x, float), J.shape) for x in fun(c, I1 / J23, I2 / J43))
    V = dV.sum(1)
    v = (J * dV).sum(1)
    pbar = bulk * (v / V - 1.0)
    h = np.einsum("hqiJ,hqaJ->hqai", H, dNdX)
    f = np.einsum("hqiJ,hqaJ->hqai", F, dNdX)
    b = np.einsum("hqik,hqak->hqai", B, f)
    d1 = (2 * f - (2.0 / 3.0) * I1[..., None, None] * h) / J23[..., None, None]
    d2 = (2 * I1[..., None, None] * f - 2 * b - (4.0 / 3.0) * I2[..., None, None] * h) / J43[..., None, None]
    g = np.einsum("hq,hqai->hai", J * dV, h).reshape(nh, 24)
    r = np.einsum("hq,hqai->hai", dV * W1, d1) + np.einsum("hq,hqai->hai", dV * W2, d2)
    r = r.reshape(nh, 24) + pbar[:, None] * g
    energy = float(np.sum(dV * psi) + np.sum(V * 0.5 * bulk * (v / V - 1) ** 2))
    if not tangent:
        return r, None, energy
    pg = (pbar if p_geo is None else np.asarray(p_geo))[:, None] * J * dV  # (h, q)
    s = np.einsum("hqaJ,hqbJ->hqab", dNdX, dNdX)
    ff = np.einsum("hqai,hqbi->hqab", f, f)
    eye = np.eye(3)

    def outer(x, y):  # x_ai y_bk
        return np.einsum("hqai,hqbk->hqaibk", x, y)

    def swap(x, y):  # x_bi y_ak
        return np.einsum("hqbi,hqak->hqaibk", x, y)

    d2I1 = (
        2 * np.einsum("hqab,ik->hqaibk", s, eye)
        - (4.0 / 3.0) * (outer(h, f) + outer(f, h))
        + (4.0 / 9.0) * I1[..., None, None, None, None] * outer(h, h)
        + (2.0 / 3.0) * I1[..., None, None, None, None] * swap(h, h)
    ) / J23[..., None, None, None, None]
    I1e, I2e = I1[..., None, None, None, None], I2[..., None, None, None, None]
    d2I2 = (
        4 * outer(f, f)
        + 2 * np.einsum("hqab,ik->hqaibk", I1[..., None, None] * s - ff, eye)
        - 2 * swap(f, f)
        - 2 * np.einsum("hqik,hqab->hqaibk", B, s)
        - (8.0 / 3.0) * I1e * (outer(h, f) + outer(f, h))
        + (8.0 / 3.0) * (outer(h, b) + outer(b, h))
        + I2e * ((16.0 / 9.0) * outer(h, h) + (4.0 / 3.0) * swap(h, h))
    ) / J43[..., None, None, None, None]
    e = (slice(None), slice(None)) + (None,) * 4
    Kq = (
        W1[e] * d2I1
        + W2[e] * d2I2
        + W11[e] * outer(d1, d1)
        + W12[e] * (outer(d1, d2) + outer(d2, d1))
        + W22[e] * outer(d2, d2)
    ) * dV[e] + pg[e] * (outer(h, h) - swap(h, h))
    K = Kq.sum(1).reshape(nh, 24, 24) + (bulk / V)[:, None, None] * g[:, :, None] * g[:, None, :]
    return r, K, energy


# --------------------------------------------------------------------------------------
# Compiled assembly (numba): the same element as q1p0_neo_hooke, fused with the scatter
# into the global vector / the CSR data of a fixed pattern. q1p0_neo_hooke stays the
# readable reference the compiled kernels are tested against.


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


@_nb.njit(cache=True, fastmath=False)
def _law_point(law, c, f, Jq, dNq, dVq, pbar, pgeo, hq, fq, B, bq, d1, d2, re, Ke, tangent):  # noqa: PLR0912, PLR0915 - a numba kernel: one fused loop, unrolled by hand
    """One Gauss point of a general isochoric law (module docstring): adds its nodal forces
    to re (8, 3) and, with ``tangent``, its stiffness to the upper block triangle (b >= a)
    of Ke (24, 24); fills hq, fq (as :func:`_cell_point`); B (3, 3), bq, d1, d2 (8, 3) are
    work arrays. Returns its strain energy. Laws of I1_bar alone (Yeoh) fold W11 d1 d1^T
    into the Neo-Hooke terms plus one f f^T term; Mooney-Rivlin takes the I2_bar terms
    (constant W2); a law with second derivatives in I2_bar is refused (its rank-one terms
    are in the numpy reference only)."""
    I1 = _cell_point(f, Jq, dNq, hq, fq)
    i1_only = law == YEOH  # psi of I1_bar alone: no I2, B, b_a terms
    I2 = 0.0
    if not i1_only:
        trB2 = 0.0
        for i in range(3):
            for k in range(3):
                B[i, k] = f[i, 0] * f[k, 0] + f[i, 1] * f[k, 1] + f[i, 2] * f[k, 2]
        for i in range(3):
            for k in range(3):
                trB2 += B[i, k] * B[i, k]
        I2 = 0.5 * (I1 * I1 - trB2)
        for a in range(8):
            for i in range(3):
                bq[a, i] = B[i, 0] * fq[a, 0] + B[i, 1] * fq[a, 1] + B[i, 2] * fq[a, 2]
    J23 = Jq ** (2.0 / 3.0)
    J43 = J23 * J23
    psi, W1, W2, W11, W12, W22 = isochoric(law, c, I1 / J23, I2 / J43)
    g1 = dVq / J23
    g2 = dVq / J43
    pJr = pbar * Jq * dVq
    al = 2.0 * W1 * g1 + 2.0 * I1 * W2 * g2
    be = -2.0 / 3.0 * I1 * W1 * g1 - 4.0 / 3.0 * I2 * W2 * g2 + pJr
    ga = -2.0 * W2 * g2
    for a in range(8):
        for i in range(3):
            re[a, i] += al * fq[a, i] + be * hq[a, i]
            if not i1_only:
                re[a, i] += ga * bq[a, i]
    if not tangent:
        return psi * dVq
    pJ = pgeo * Jq * dVq
    w1 = 2.0 * W1 * g1
    w2 = W2 * g2
    cs = w1 + 2.0 * I1 * w2  # (dN_a . dN_b) d_ik
    chf = -2.0 / 3.0 * w1 - 8.0 / 3.0 * I1 * w2  # h_ai f_bk + f_ai h_bk
    chh = 2.0 / 9.0 * I1 * w1 + 16.0 / 9.0 * I2 * w2 + pJ  # h_ai h_bk
    csw = I1 * w1 / 3.0 + 4.0 / 3.0 * I2 * w2 - pJ  # h_bi h_ak
    cff = 4.0 * w2  # f_ai f_bk
    if i1_only:
        # W11 dV d1 d1^T, d1 = J^(-2/3) (2 f - 2/3 I1 h)
        q11 = W11 * dVq / J43
        cff += 4.0 * q11
        chf -= 4.0 / 3.0 * I1 * q11
        chh += 4.0 / 9.0 * I1 * I1 * q11
        # [h f] [[chh, chf], [chf, cff]] [h f]^T: val = h_ai U_bk + f_ai W_bk + csw h_bi h_ak
        for b in range(8):
            for k in range(3):
                d1[b, k] = chh * hq[b, k] + chf * fq[b, k]
                d2[b, k] = chf * hq[b, k] + cff * fq[b, k]
        for a in range(8):
            for b in range(a, 8):
                s = cs * (dNq[a, 0] * dNq[b, 0] + dNq[a, 1] * dNq[b, 1] + dNq[a, 2] * dNq[b, 2])
                for i in range(3):
                    hai = hq[a, i]
                    fai = fq[a, i]
                    chbi = csw * hq[b, i]
                    for k in range(3):
                        val = hai * d1[b, k] + fai * d2[b, k] + chbi * hq[a, k]
                        if i == k:
                            val += s
                        Ke[3 * a + i, 3 * b + k] += val
        return psi * dVq
    m2 = -2.0 * w2  # f_bi f_ak, (f_a . f_b) d_ik and B_ik (dN_a . dN_b)
    chb = 8.0 / 3.0 * w2  # h_ai b_bk + b_ai h_bk
    if W11 != 0.0 or W12 != 0.0 or W22 != 0.0:
        # a law of I1_bar and I2_bar with second derivatives needs the rank-one terms
        # dV [W11 d1 d1^T + W12 (d1 d2^T + d2 d1^T) + W22 d2 d2^T] (q1p0_hyperelastic has them)
        raise NotImplementedError("second derivatives of an I2_bar law: not in the compiled kernel")
    # Mooney-Rivlin: val = h_ai U_bk + f_ai W_bk + chb b_ai h_bk + the swap and d_ik terms
    for b in range(8):
        for k in range(3):
            d1[b, k] = chh * hq[b, k] + chf * fq[b, k] + chb * bq[b, k]
            d2[b, k] = chf * hq[b, k] + cff * fq[b, k]
    for a in range(8):
        for b in range(a, 8):
            sab = dNq[a, 0] * dNq[b, 0] + dNq[a, 1] * dNq[b, 1] + dNq[a, 2] * dNq[b, 2]
            fab = fq[a, 0] * fq[b, 0] + fq[a, 1] * fq[b, 1] + fq[a, 2] * fq[b, 2]
            diag = cs * sab + m2 * fab
            msab = m2 * sab
            for i in range(3):
                hai = hq[a, i]
                fai = fq[a, i]
                cbai = chb * bq[a, i]
                chbi = csw * hq[b, i]
                mfbi = m2 * fq[b, i]
                for k in range(3):
                    val = (
                        hai * d1[b, k]
                        + fai * d2[b, k]
                        + cbai * hq[b, k]
                        + chbi * hq[a, k]
                        + mfbi * fq[a, k]
                        + msab * B[i, k]
                    )
                    if i == k:
                        val += diag
                    Ke[3 * a + i, 3 * b + k] += val
    return psi * dVq


def assemble_residual(conn, dNdX, dV, u, mu, bulk, r, v_out, g_out):
    """r (ndof,) += internal forces of all cells; v_out (h,) the deformed cell volumes and
    g_out (h, 24) their gradients d v / d u (for the linearised pressure update). Returns
    the strain energy. ``mu``: the isochoric law, a :class:`Law` or a float (the Neo-Hooke
    shear modulus)."""
    law, c = _law_args(mu)
    return _assemble(conn, dNdX, dV, u, law, c, bulk, v_out, _NO_POS, r, _NO_DATA, v_out, g_out, False)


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
    point. Returns the strain energy. ``mu``: the isochoric law, a :class:`Law` or a float
    (the Neo-Hooke shear modulus)."""
    law, c = _law_args(mu)
    return _assemble(conn, dNdX, dV, u, law, c, bulk, p_geo, pos, r, data, v_out, g_out, True)


@_nb.njit(cache=True, fastmath=False)
def _assemble(conn, dNdX, dV, u, law, c, bulk, p_geo, pos, r, data, v_out, g_out, tangent):  # noqa: PLR0912, PLR0915 - a numba kernel: one fused loop, unrolled by hand
    """The element loop of both assemblies (``tangent``: also the cell tangents); ``law``,
    ``c``: the isochoric law id and its parameters (C10, C01, C20, C30). The Neo-Hooke
    branch is the original loop (mu = 2 C10 exactly); other laws go through
    :func:`_law_point`."""
    mu = 2.0 * c[0]
    general = law != NEO_HOOKE
    Bw = np.empty((3, 3))
    bq = np.empty((8, 3))
    d1 = np.empty((8, 3))
    d2 = np.empty((8, 3))
    re = np.empty((8, 3))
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
        if general:
            re[:, :] = 0.0
            for q in range(8):
                energy += _law_point(
                    law, c, F[q], J[q], dNdX[e, q], dV[e, q], pbar, p_geo[e], hq, fq, Bw, bq, d1, d2, re, Ke, tangent
                )
                for a in range(8):
                    for i in range(3):
                        g[a, i] += J[q] * dV[e, q] * hq[a, i]
            for a in range(8):
                n = 3 * conn[e, a]
                for i in range(3):
                    r[n + i] += re[a, i]
        else:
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
                                val = (
                                    c1 * (hai * fq[b, k] + fai * hq[b, k])
                                    + c2 * hai * hq[b, k]
                                    + c3 * hq[b, i] * hq[a, k]
                                )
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
