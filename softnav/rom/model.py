"""The hyper-reduced model and its Newton solver: the full model's physics in reduced
coordinates q (u = Phi q, Phi orthonormal, zero on the clamp).

Residual R(q, p) = f_solid,r(q) + f_fibre,r(q) - sum_k p_k l_k(q) - g_r, with the solid cells,
the wrap's fibre points and each chamber's pressure faces hyper-reduced by ECSW samples and
weights (:mod:`softnav.rom.sampled`), and the gravity load g_r = Phi^T f_g projected once
(a dead load: exact). Its tangent K_r = dR/dq is exact (consistent cell pressures, the
sampled load stiffness of the follower pressure), so Newton converges quadratically and
the sensitivities dq/dp_k = K_r^-1 l_k are exact for the reduced model. The tip pose is the
same Kabsch fit of the tip-face nodes as the full model (``softnav.fem.solve.tip_pose``),
on u_tip = Phi_tip q.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from softnav.fem.solve import TipPose
from softnav.rom.sampled import FaceFamily, FibreFamily, QuadraticFaces, SolidFamily, node_dofs


@dataclass
class RomSample:
    """The ECSW sample: element ids and weights of each family.

    hexes, hex_w : (E_h,) int, float (rows of ``model.conn``); fibres, fibre_w : (E_f,) the
    wrap's fibre points (rows of ``model.fibre_conn``); faces[k], face_w[k] : chamber k's
    sampled faces (row ids in ``mesh.pressure_faces[k]``) and weights."""

    hexes: np.ndarray
    hex_w: np.ndarray
    fibres: np.ndarray
    fibre_w: np.ndarray
    faces: list
    face_w: list

    @classmethod
    def full(cls, model) -> "RomSample":
        """Every element with weight 1 (the projection without hyper-reduction)."""
        nf = [len(f) for f in model.mesh.pressure_faces]
        return cls(
            np.arange(len(model.conn)),
            np.ones(len(model.conn)),
            np.arange(len(model.fibre_conn)),
            np.ones(len(model.fibre_conn)),
            [np.arange(k) for k in nf],
            [np.ones(k) for k in nf],
        )

    @property
    def n_elements(self) -> int:
        """Number of sampled elements: cells, fibre points and the faces of every chamber."""
        return int(len(self.hexes) + len(self.fibres) + sum(len(f) for f in self.faces))


@nb.njit(cache=True)
def _kabsch(X0c, x):
    """R (3, 3) and centroid c (3,) of the best-fit rotation of centred X0c onto x (n, 3)."""
    c = np.zeros(3)
    n = x.shape[0]
    for i in range(n):
        for j in range(3):
            c[j] += x[i, j]
    c /= n
    H = np.zeros((3, 3))
    for i in range(n):
        for a in range(3):
            for b in range(3):
                H[a, b] += X0c[i, a] * (x[i, b] - c[b])
    U, _, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0.0:
        D = np.eye(3)
        D[2, 2] = -1.0
        R = Vt.T @ D @ U.T
    return R, c


class ReducedModel:
    """The reduced model of a full :class:`softnav.fem.model.Model`.

    Parameters
    ----------
    model : the full model (mesh, element, law, fibres, loads; its state is not used)
    basis : (ndof, n) float, orthonormal, zero on the clamped dofs
    sample : the ECSW sample (:meth:`RomSample.full` for plain Galerkin projection)
    """

    def __init__(self, model, basis: np.ndarray, sample: RomSample, offset: np.ndarray | None = None):
        basis = np.ascontiguousarray(basis, float)
        u0 = np.zeros(model.ndof) if offset is None else np.asarray(offset, float).ravel()
        self.offset = u0
        if basis.ndim != 2 or basis.shape[0] != model.ndof:
            raise ValueError(f"basis: expected ({model.ndof}, n), got {basis.shape}")
        self.basis = basis
        self.n = basis.shape[1]
        self.n_chambers = model.mesh.n_chambers
        self.sample = sample
        self.solid = SolidFamily(model, sample.hexes, basis, sample.hex_w, u0)
        self.fibre = FibreFamily(model, sample.fibres, basis, sample.fibre_w, u0)
        # each chamber's sampled faces, or their exact polynomial (softnav.rom.local)
        self.faces: list[FaceFamily | QuadraticFaces] = [
            FaceFamily(model, k, sample.faces[k], basis, sample.face_w[k], u0) for k in range(self.n_chambers)
        ]
        self.g_r = basis.T @ model.f_gravity
        tip = np.asarray(model.mesh.tip_nodes, np.int64)
        self.Phi_tip = np.ascontiguousarray(basis[node_dofs(tip[:, None]).ravel()])
        Xt = model.mesh.points[tip]
        self.X_tip = Xt + u0.reshape(-1, 3)[tip]  # the tip nodes at q = 0
        self._Xtc = np.ascontiguousarray(Xt - Xt.mean(0))
        self.size_mm = model.size_mm

    def residual(self, q: np.ndarray, p_kpa: np.ndarray, gscale: float = 1.0, tangent: bool = True):
        """R (n,), K_r (n, n) or None, and the reduced unit-pressure loads L (n, N) at q."""
        n = self.n
        R = np.zeros(n)
        K = np.zeros((n, n))
        self.solid.add(q, R, K, tangent)
        self.fibre.add(q, R, K, tangent)
        L = np.zeros((n, self.n_chambers))
        for k, fam in enumerate(self.faces):
            fam.p_mpa = float(p_kpa[k]) * 1e-3
            lk = np.zeros(n)
            fam.add(q, lk, K, tangent and fam.p_mpa != 0.0)
            L[:, k] = lk
        R -= L @ (np.asarray(p_kpa, float) * 1e-3) + gscale * self.g_r
        return R, (K if tangent else None), L

    def displacement(self, q: np.ndarray) -> np.ndarray:
        """(n_nodes, 3) reconstructed displacement Phi q."""
        return (self.offset + self.basis @ q).reshape(-1, 3)

    def tip(self, q: np.ndarray):
        """(R (3, 3), centroid (3,)) of the tip face at q."""
        x = self.X_tip + (self.Phi_tip @ q).reshape(-1, 3)
        return _kabsch(self._Xtc, x)

    def newton(self, solver) -> "ReducedNewton":
        """The warm-started solver of this model (:class:`ReducedNewton`; the local model's
        is :class:`softnav.rom.local.LocalNewton`)."""
        return ReducedNewton(self, solver)

    def pose(self, q: np.ndarray):
        """The full model's :class:`softnav.fem.solve.TipPose` of the tip at q."""
        R, c = self.tip(q)
        axis = R[:, 2].copy()
        bend = math.degrees(math.acos(float(np.clip(axis[2], -1.0, 1.0))))
        steer = math.degrees(math.atan2(axis[1], axis[0])) if math.hypot(axis[0], axis[1]) > 1e-12 else 0.0
        return TipPose(c, axis, R, bend, steer)


@dataclass
class RomResult:
    """A reduced solve: as :class:`softnav.fem.solve.SolveResult` plus q and dq/dp."""

    pressure_kpa: np.ndarray
    converged: bool
    newton_iterations: int
    residual: float
    seconds: float
    q: np.ndarray
    pose: TipPose | None = None
    dpos_du: np.ndarray | None = None  # (3, N) mm/kPa
    daxis_du: np.ndarray | None = None  # (3, N) 1/kPa
    dq_dp: np.ndarray | None = None  # (n, N) per kPa
    increments: int = 1
    message: str = ""
    timing: dict = field(default_factory=dict)


class ReducedNewton:
    """Newton-Raphson on R(q, p) = 0 from the current state (warm start).

    Predictor: q += dq/dp (p - p_prev) with the sensitivity of the previous solution (the
    tangent predictor of the sweep's continuation, exact to first order). Converged when
    |R| < tol_force * max(1, |f_ext| 1e3) and the correction |dq| (= |Phi dq| in mm, Phi
    orthonormal) < tol_displacement_mm, the correction then applied (the full Newton's
    criterion, ``softnav.fem.solve.Newton``). A step that fails (non-finite residual,
    no convergence in max_newton) is retried from the previous solution in load increments
    halved down to 1/max_increments.
    """

    def __init__(self, rom: ReducedModel, solver, q0: np.ndarray | None = None):
        self.rom = rom
        self.solver = solver
        self.q = np.zeros(rom.n) if q0 is None else np.array(q0, float)
        self.p_kpa = np.zeros(rom.n_chambers)
        self.gscale = 0.0 if q0 is None else 1.0
        self._dq_dp: np.ndarray | None = None
        self._K: np.ndarray | None = None
        self._L: np.ndarray | None = None

    def reset(self) -> None:
        """Back to rest: the next solve starts from q = 0 without gravity, in load increments
        (after a failed warm solve: the plant and the online Jacobian retry from here)."""
        self.q = np.zeros(self.rom.n)
        self.p_kpa = np.zeros(self.rom.n_chambers)
        self.gscale = 0.0
        self._dq_dp = self._K = self._L = None

    def _iterate(self, q, p_kpa, gscale):
        s = self.solver
        fext = float(np.linalg.norm(np.asarray(p_kpa) * 1e-3)) + gscale
        rtol = s.tol_force * max(1.0, fext * 1e3)
        rn = math.inf
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for it in range(s.max_newton):
                R, K, L = self.rom.residual(q, p_kpa, gscale)
                rn = float(np.linalg.norm(R))
                if not math.isfinite(rn):
                    return False, it + 1, rn
                try:
                    dq = -np.linalg.solve(K, R)
                except np.linalg.LinAlgError:
                    return False, it + 1, rn
                dn = float(np.linalg.norm(dq))
                if not math.isfinite(dn) or dn > 1e3 * self.rom.size_mm:
                    return False, it + 1, rn
                q += dq
                if dn < s.tol_displacement_mm and rn < rtol:
                    self._K, self._L = K, L
                    return True, it + 1, rn
        return False, s.max_newton, rn

    def solve(
        self, p_kpa, with_sensitivity: bool = False, predictor: bool = True, increments: int | None = None
    ) -> RomResult:
        """Solve at p_kpa (N,) kPa with full gravity from the current state, in one step when
        warm (gravity on), else in ``solver.increments`` (the full model's load path from
        rest) unless ``increments`` says otherwise."""
        t0 = time.perf_counter()
        p_target = np.asarray(p_kpa, float)
        p0, g0, q0 = self.p_kpa.copy(), self.gscale, self.q.copy()
        n0 = increments or (1 if g0 == 1.0 else self.solver.increments)
        total, lam, dlam, n_inc, rn = 0, 0.0, 1.0 / n0, 0, 0.0
        s = self.solver
        pred = self._dq_dp if (predictor and g0 == 1.0) else None
        while lam < 1.0 - 1e-12:
            dlam = min(dlam, 1.0 - lam)
            lt = lam + dlam
            p = p0 + lt * (p_target - p0)
            q = self.q.copy()
            if pred is not None:
                q += pred @ (p - (p0 + lam * (p_target - p0)))
            ok, it, rn = self._iterate(q, p, g0 + lt * (1.0 - g0))
            total += it
            if ok:
                self.q, lam, n_inc = q, lt, n_inc + 1
                pred = None
                if it <= 4:
                    dlam *= 1.5
            else:
                dlam *= 0.5
                pred = None
                if dlam < 1.0 / s.max_increments:
                    self.q, self.p_kpa, self.gscale = q0, p0, g0
                    return RomResult(
                        p_target, False, total, rn, time.perf_counter() - t0, q0.copy(),
                        increments=n_inc, message=f"did not converge: stalled at load factor {lam:.4f}",
                    )  # fmt: skip
        self.p_kpa, self.gscale = p_target.copy(), 1.0
        assert self._K is not None and self._L is not None
        self._dq_dp = np.linalg.solve(self._K, self._L) * 1e-3
        res = RomResult(p_target, True, total, rn, 0.0, self.q.copy(), increments=n_inc, dq_dp=self._dq_dp)
        res.pose = self.rom.pose(self.q)
        if with_sensitivity:
            res.dpos_du, res.daxis_du = self.sensitivity()
        res.seconds = time.perf_counter() - t0
        return res

    def sensitivity(self, h: float = 1e-3):
        """d(tip position)/du (3, N) mm/kPa and d(tip axis)/du (3, N) per kPa at the solution:
        dq/dp from the tangent of the last Newton iteration (within the last correction of
        the returned state, as the full model's ``Newton.sensitivity``), the Kabsch fit
        differentiated by a central difference of step h kPa along Phi dq/dp."""
        assert self._dq_dp is not None
        N = self._dq_dp.shape[1]
        dpos, dax = np.zeros((3, N)), np.zeros((3, N))
        for k in range(N):
            dq = h * self._dq_dp[:, k]
            Rp, cp = self.rom.tip(self.q + dq)
            Rm, cm = self.rom.tip(self.q - dq)
            dpos[:, k] = (cp - cm) / (2 * h)
            dax[:, k] = (Rp[:, 2] - Rm[:, 2]) / (2 * h)
        return dpos, dax
