"""Pure, vectorised element kernels of the wrap fibres, pressure and gravity (the solid is in
softnav.fem.solid).

Units: mm, N, MPa (= N/mm^2). All functions take arrays and return element vectors /
matrices; assembly into the global system is done by :mod:`softnav.fem.model`.
"""

from __future__ import annotations

import numpy as np

from softnav.fem.solid import HEX20, QUAD8, Element, body_force, gauss_legendre

#: Width (in axial strain) of the C1 ramp that regularises the slack of a tension-only
#: fibre (:func:`slack_ramp`). Why 1e-8:
#: * it must lie far below the strains of the taut fibres, so that no taut fibre sits on
#:   the ramp and its force is the linear law's to EA eps / 2 = 1e-4 N (on the 23,000 N
#:   EA of a ci ring chord, against 0.6 N peak tension at 30 kPa). The rings are stiff:
#:   taut strains are 1e-6 per kPa of chamber pressure (4e-5 at 30 kPa, 2e-7 at the 0.2 kPa
#:   of the small-pressure linearity test), while slack ones reach -2e-2;
#: * measured, Newton iterations from rest on the ci robot at [30,0,0] / [30,30,30] /
#:   [55,0,0] kPa: eps = 0 (sharp max) 50/28/65, 1e-9 50/28/64, 1e-8 50/28/64,
#:   1e-7 57/28/67, 1e-6 72/27/85, 1e-5 77/25/172 (before the taut tangent at e = 0, see
#:   below; with it 1e-8 takes 45/21/57, 1e-7 52/21/59). A wider ramp is no help: taut
#:   fibres then converge on its curved part, where Newton's basin is ~eps wide and the
#:   iterates stall. Re-measured on the 20-node ci mesh at [30,0,0] kPa: 1e-8 49,
#:   1e-6 76, 1e-5 83 iterations (tip within 1.1e-4 mm). 1e-8 is the widest that costs
#:   nothing; it keeps the residual C1, so
#:   Newton stays locally quadratic even at a solution with a fibre right at slack
#:   (tests/verification/test_fibres.py).
SLACK_STRAIN = 1e-8


def slack_ramp(e: np.ndarray, eps: float = SLACK_STRAIN):
    """Tension-only fibre law: the C1 ramp s(e) that replaces max(e, 0).

    e : (t,) float axial strain; eps : ramp width (> 0), or 0 for the sharp max(e, 0).
    s = 0 (e <= 0), e^2 / (2 eps) (0 < e < eps), e - eps/2 (e >= eps); s' = clip(e/eps, 0, 1).
    Zero force at and below zero strain (a slack thread; the rest state is stress free),
    a continuous tangent, exactly linear beyond eps (offset by eps/2).

    One exception: at exactly e = 0, the stress-free reference state (the only state
    where a strain is exactly zero in floating point), s' = 1, the taut branch. Every fibre
    sits there at rest, so the first Newton step from rest would otherwise see no wrap at
    all and inflate the chambers unconstrained (measured on the ci robot: 12 instead of 17
    iterations at 0.2 kPa, 45 instead of 50 at [30,0,0] kPa).
    Returns s, ds : (t,) float.
    """
    e = np.asarray(e, float)
    if eps <= 0:
        return np.maximum(e, 0.0), (e >= 0).astype(float)
    ds = np.where(e == 0.0, 1.0, np.clip(e / eps, 0.0, 1.0))
    s = np.where(e >= eps, e - 0.5 * eps, np.where(e > 0.0, 0.5 * e * e / eps, 0.0))
    return s, ds


#: the wrap's quadrature on its quadrilateral faces: 2 x 2 Gauss points. Measured on the ci
#: robot at 10 kPa (gravity on): 3 x 3 points move the tip by 0.04 % (3.1252 -> 3.1240 mm),
#: and 2 x 2 keeps the hoop constraint below the face's displacement modes (4 constraints
#: against ~6 free hoop/radial dofs per face), so the near-inextensible wrap cannot lock.
WRAP_FACE = Element("quad8", QUAD8.nodes, *gauss_legendre(2, 2), QUAD8.shape)


def hoop_fibres(X: np.ndarray, density_mm: np.ndarray, element: Element = WRAP_FACE):
    """The wrap as tension-only hoop fibres at the quadrature points of its faces.

    X : (f, m, 3) float reference face nodes (``element``'s order) on a cylinder whose axis
    is parallel to z; density_mm : (f,) float fibre cross-section per unit wrapped length
    (A_f / pitch, mm^2/mm). At each point the hoop direction is a = e_z x n (n the face
    normal) and the fibre's stretch is lambda = |F a| = |sum_a B_a x_a| with
    B_a = alpha dN_a/dxi + beta dN_a/deta, the tangent-plane components of a
    (sum_a B_a X_a = a, a unit vector). Each point stands for the fibre volume
    V = density w J (J the face's area element), so the fibres' energy
    sum V E/2 s(lambda - 1)^2 is the membrane int (E A_f / p) / 2 s(e)^2 dA of the wound
    thread. Returns B (f q, m) and V (f q,) mm^3 (face-major)."""
    _, dN = element.shape(element.points)
    G1 = np.einsum("qa,fai->fqi", dN[:, :, 0], X)
    G2 = np.einsum("qa,fai->fqi", dN[:, :, 1], X)
    nrm = np.cross(G1, G2)
    J = np.linalg.norm(nrm, axis=2)
    a = np.cross(np.array([0.0, 0.0, 1.0]), nrm)
    a /= np.linalg.norm(a, axis=2, keepdims=True)
    g11, g12, g22 = (G1 * G1).sum(2), (G1 * G2).sum(2), (G2 * G2).sum(2)
    b1, b2 = (G1 * a).sum(2), (G2 * a).sum(2)
    det = g11 * g22 - g12 * g12
    alpha, beta = (g22 * b1 - g12 * b2) / det, (g11 * b2 - g12 * b1) / det
    B = alpha[:, :, None] * dN[None, :, :, 0] + beta[:, :, None] * dN[None, :, :, 1]
    V = np.asarray(density_mm, float)[:, None] * element.weights[None, :] * J
    return B.reshape(-1, X.shape[1]), V.ravel()


def fibre_force_stiffness(x: np.ndarray, B: np.ndarray, EV: np.ndarray, eps: float = SLACK_STRAIN):
    """Tension-only fibres at points (geometrically exact; :func:`hoop_fibres`).

    x : (p, m, 3) float deformed nodes of each point's face; B : (p, m) its direction
    operator (t = sum_a B_a x_a, |t| = 1 at rest); EV : (p,) float modulus x fibre volume.
    e = |t| - 1, N = EV s(e) (:func:`slack_ramp`), n = t / |t|:
    r_a = N B_a n, K_ab = B_a B_b (EV s'(e) n n^T + N / |t| (I - n n^T)).
    A two-node truss of length L and area A is the case B = (-1/L, 1/L), V = A L.
    Returns r : (p, 3m) and K : (p, 3m, 3m)."""
    t = np.einsum("pa,pai->pi", B, x)
    lam = np.linalg.norm(t, axis=1)
    n = t / lam[:, None]
    s, ds = slack_ramp(lam - 1.0, eps)
    N = EV * s
    r = (N[:, None, None] * B[:, :, None]) * n[:, None, :]
    nn = n[:, :, None] * n[:, None, :]
    k3 = (EV * ds)[:, None, None] * nn + (N / lam)[:, None, None] * (np.eye(3) - nn)
    K = np.einsum("pa,pb,pij->paibj", B, B, k3)
    p, m = B.shape
    return r.reshape(p, 3 * m), K.reshape(p, 3 * m, 3 * m)


def fibre_strain(x: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Engineering strain |sum_a B_a x_a| - 1 of each fibre point (:func:`hoop_fibres`).

    x : (p, m, 3) float deformed nodes; B : (p, m). Returns (p,) float."""
    return np.linalg.norm(np.einsum("pa,pai->pi", B, x), axis=1) - 1.0


def _skew(v):
    """(..., 3) -> (..., 3, 3) with skew(v) @ w = v x w."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def follower_pressure(x: np.ndarray, tangent: bool = True, element: Element = QUAD8):
    """Load of a unit follower pressure on quadrilateral faces and its configuration derivative.

    x : (f, m, 3) float deformed face nodes (``element``'s order: corners counter-clockwise,
    then midsides), ordered so that the right-hand normal points out of the solid. The
    traction of a pressure p is t = -p n da (Nanson, deformed area).
    Returns f : (f, 3m) the nodal load per unit pressure, f_a = -int N_a (x_xi x x_eta) dxi deta,
    and Kp : (f, 3m, 3m) = d f / d x (not symmetric element-wise), or None if not ``tangent``.
    """
    nf, m = x.shape[:2]
    Nq, dNq = element.shape(element.points)
    f = np.zeros((nf, m, 3))
    K = np.zeros((nf, m, 3, m, 3))
    for N, dN, wq in zip(Nq, dNq, element.weights):
        dxi, deta = dN[:, 0], dN[:, 1]
        a = np.einsum("b,fbi->fi", dxi, x)  # x_xi
        b = np.einsum("b,fbi->fi", deta, x)  # x_eta
        nda = wq * np.cross(a, b)
        f -= N[None, :, None] * nda[:, None, :]
        if not tangent:
            continue
        # d(a x b)/dx_c = dxi_c * (-skew(b)) + deta_c * skew(a)
        Sa, Sb = _skew(a), _skew(b)
        dn = wq * (-dxi[None, :, None, None] * Sb[:, None] + deta[None, :, None, None] * Sa[:, None])  # (f, c, i, j)
        K -= N[None, :, None, None, None] * dn.transpose(0, 2, 1, 3)[:, None]  # (f, a, i, c, j)
    return f.reshape(nf, 3 * m), (K.reshape(nf, 3 * m, 3 * m) if tangent else None)


def hex_body_force(X: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Consistent nodal loads int N_a b dV of a constant body force b (force per reference
    volume) on the model's cells (:data:`softnav.fem.solid.HEX20`).

    X : (h, 20, 3) float; b : (3,) float (N/mm^3). Returns (h, 20, 3) float.
    """
    return body_force(X, b, HEX20)


def kabsch(X: np.ndarray, x: np.ndarray):
    """Best-fit rotation R and translation of point set X onto x (least squares).

    X, x : (n, 3) float. Returns R : (3, 3) proper rotation, c : (3,) centroid of x.
    """
    Xc, xc = X - X.mean(0), x - x.mean(0)
    U, _, Vt = np.linalg.svd(Xc.T @ xc)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, x.mean(0)


def chamber_volume(x: np.ndarray, element: Element = QUAD8) -> float:
    """Volume (mm^3) enclosed by one chamber's wall faces and the base plane z = 0.

    x : (f, m, 3) deformed face nodes (``element``'s order), normals pointing out of the
    solid (into the chamber). By the divergence theorem with the field (0, 0, z),
    V = -int z n_z da over the faces (the sign because the normals point into the cavity),
    integrated by the faces' own quadrature on their own (quadratic) geometry: exact for
    the meshed surface (the integrand is a polynomial of degree <= 5 per direction, which
    3-point Gauss integrates exactly). The open end lies on the clamped base plane z = 0,
    where the integrand vanishes, so it needs no closing faces.
    """
    Nq, dNq = element.shape(element.points)
    v = 0.0
    for N, dN, wq in zip(Nq, dNq, element.weights):
        a = np.einsum("b,fbi->fi", dN[:, 0], x)
        b = np.einsum("b,fbi->fi", dN[:, 1], x)
        z = np.einsum("b,fb->f", N, x[:, :, 2])
        v -= wq * float(np.sum(z * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])))
    return v
