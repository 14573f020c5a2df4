"""Optimisation-based inverse kinematics (paper eq. 6-7).

The paper minimises the total pressure change ``sum(du)`` subject to
``J du = dy_des`` and ``0 <= u + du <= u_max``.  That LP is degenerate (its
optimum is usually a vertex, often not unique, and unbounded without the
pressure box), so the well-posed QP

    min_du  1/2 lambda |du|^2 + w 1^T du
    s.t.    J du = dy_des,   lo <= du <= hi                         (1)

is solved, with ``lo = max(-u, -du_max)``, ``hi = min(u_max - u, du_max)``
(``du_max`` is an optional per-chamber trust region).  ``lambda > 0`` makes
it strictly convex (unique solution, continuous in J and dy); ``w > 0``
keeps the paper's intent of low total pressure: without active bounds the
solution is ``du = J^+ dy - (w / lambda) (I - J^+ J) 1``, i.e. the minimum-norm
step plus a pull of ``w / lambda`` kPa per step towards lower pressure along
the null space of J.  Defaults: ``lambda = 1 kPa^-2``, ``w = 0.1 kPa^-1``
(image units are the normalised image plane).

An optional linear inequality ``a^T du <= b`` joins the bounds of (1) and (2) (the
wall-force limit, :func:`softnav.control.load_estimate.wall_force_row`): a bound on a
combination of the chambers. Its ``b`` is raised to the smallest ``a^T du`` the box allows
when it lies below it (the step then moves as far along ``-a`` as the box lets it).

If (1) is infeasible (dy out of reach within the bounds, or a rank-deficient
J), detected by the equality residual ``|J du - dy| > eq_tol`` (whatever the
solver status), the least-squares step

    min_du  |J du - dy|^2 + mu |du|^2   s.t.  lo <= du <= hi        (2)

is taken instead and flagged ``status = "fallback_ls"`` (``mu = 1e-6``).  If
that fails too, the command holds (``du = 0``, ``status = "failed"``).

When J has full row rank and the closed form above lies strictly inside the box, it is
the optimum of (1) and is returned directly (``solver_status = "closed_form"``, exact and
~50x cheaper); otherwise both problems are solved by OSQP with ``eps_abs = eps_rel = 1e-9``, ``polishing = True``,
``max_iter = 20000``: either through ``qpsolvers`` (a fresh problem per call,
the default) or through an :class:`OsqpWorkspace` that sets up each OSQP
problem once and only updates its numbers afterwards (warm started).  The
final command is always clipped to ``[0, u_max]`` and checked.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class IKParams:
    """Weights, bounds and solver tolerances of the IK step.

    Attributes
    ----------
    u_max_kpa : float
        Upper pressure bound (the lower one is 0).
    lam : float
        Quadratic weight lambda (kPa^-2), > 0.
    w : float
        Linear weight on the total pressure change (kPa^-1), >= 0.
    du_max_kpa : float or None
        Per-chamber step cap |du_i| <= du_max (trust region), > 0.
    mu : float
        Damping of the least-squares fallback, > 0.
    eq_tol : float
        Largest accepted |J du - dy| (image units) for the equality-constrained step.
    eps : float
        OSQP absolute and relative tolerances.
    max_iter : int
        OSQP iteration limit.
    """

    u_max_kpa: float
    lam: float = 1.0
    w: float = 0.1
    du_max_kpa: float | None = None
    mu: float = 1e-6
    eq_tol: float = 1e-6
    eps: float = 1e-9
    max_iter: int = 20000

    def __post_init__(self) -> None:
        positive = {"u_max_kpa": self.u_max_kpa, "lam": self.lam, "mu": self.mu, "eq_tol": self.eq_tol, "eps": self.eps}
        if self.du_max_kpa is not None:
            positive["du_max_kpa"] = self.du_max_kpa
        for name, value in positive.items():
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"IKParams.{name} must be finite and > 0, got {value!r}")
        if not np.isfinite(self.w) or self.w < 0.0:
            raise ValueError(f"IKParams.w must be finite and >= 0, got {self.w!r}")
        if self.max_iter < 1:
            raise ValueError(f"IKParams.max_iter must be >= 1, got {self.max_iter!r}")

    @property
    def osqp_settings(self) -> dict:
        """Settings passed to OSQP's setup."""
        return {
            "eps_abs": self.eps,
            "eps_rel": self.eps,
            "polishing": True,
            "max_iter": self.max_iter,
            "verbose": False,
        }


@dataclass(frozen=True)
class IKResult:
    """One IK step.

    Attributes
    ----------
    du : (N,) float
        Applied pressure change ``u_next - u``.
    u_next : (N,) float
        Command, always inside ``[0, u_max]``.
    status : str
        ``"optimal"`` (equality met), ``"fallback_ls"`` or ``"failed"`` (hold).
    equality_residual : float
        ``|J du - dy|`` of the applied step.
    solver_status : str
        OSQP's status of the last problem solved.
    """

    du: np.ndarray
    u_next: np.ndarray
    status: str
    equality_residual: float
    solver_status: str


def step_bounds(u: np.ndarray, u_max_kpa: float, du_max_kpa: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Box ``lo <= du <= hi`` keeping ``0 <= u + du <= u_max`` and ``|du| <= du_max``."""
    lo, hi = -u, u_max_kpa - u
    if du_max_kpa is not None:
        lo, hi = np.maximum(lo, -du_max_kpa), np.minimum(hi, du_max_kpa)
    return lo, hi


def equality_qp(jac: np.ndarray, params: IKParams) -> tuple[np.ndarray, np.ndarray]:
    """(P, q) of problem (1)."""
    n = jac.shape[1]
    return params.lam * np.eye(n), np.full(n, params.w)


def least_squares_qp(jac: np.ndarray, dy: np.ndarray, params: IKParams) -> tuple[np.ndarray, np.ndarray]:
    """(P, q) of problem (2), scaled by 2 to OSQP's 1/2 x^T P x form."""
    return 2.0 * (jac.T @ jac + params.mu * np.eye(jac.shape[1])), -2.0 * (jac.T @ dy)


def _qpsolvers_solve(P, q, A, l, u, settings, n_ineq: int = 0) -> tuple[np.ndarray | None, str]:
    """Solve ``min 1/2 x'Px + q'x, l <= A x <= u`` via qpsolvers: A's rows are the
    equalities (l == u), the box (the identity) and ``n_ineq`` rows ``A x <= u`` last."""
    import qpsolvers

    n = q.size
    n_eq = A.shape[0] - n - n_ineq
    eq = (sp.csc_matrix(A[:n_eq]), l[:n_eq]) if n_eq else (None, None)
    box = slice(n_eq, n_eq + n)
    ineq = (sp.csc_matrix(A[n_eq + n :]), u[n_eq + n :]) if n_ineq else (None, None)
    problem = qpsolvers.Problem(sp.csc_matrix(P), q, ineq[0], ineq[1], eq[0], eq[1], l[box], u[box])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = qpsolvers.solve_problem(problem, solver="osqp", **settings)
    info = sol.extras.get("info") if sol.extras else None
    return sol.x, (info.status if info is not None else "unknown")


class _OsqpProblem:
    """One OSQP problem with dense sparsity patterns, set up once and updated in place."""

    def __init__(self, P: np.ndarray, q, A: np.ndarray, l, u, settings: dict) -> None:
        import osqp

        n, m = P.shape[0], A.shape[0]
        self._p_rows, self._p_cols = np.triu_indices(n)
        order = np.lexsort((self._p_rows, self._p_cols))  # column-major
        self._p_rows, self._p_cols = self._p_rows[order], self._p_cols[order]
        p_ptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
        p_pattern = sp.csc_matrix((P[self._p_rows, self._p_cols], self._p_rows, p_ptr), shape=(n, n))
        a_pattern = sp.csc_matrix(
            (A.ravel(order="F"), np.tile(np.arange(m), n), np.arange(0, m * n + 1, m)), shape=(m, n)
        )
        self.solver = osqp.OSQP()
        self.solver.setup(P=p_pattern, q=q, A=a_pattern, l=l, u=u, **settings)
        self._fresh = True

    def solve(self, P, q, A, l, u) -> tuple[np.ndarray | None, str]:
        if not self._fresh:
            self.solver.update(q=q, l=l, u=u, Px=P[self._p_rows, self._p_cols], Ax=A.ravel(order="F"))
        self._fresh = False
        res = self.solver.solve(raise_error=False)
        return res.x, str(res.info.status)


@dataclass
class OsqpWorkspace:
    """Reusable OSQP problems for repeated IK steps of one size (fast path).

    Holds one problem per form (equality QP and least-squares fallback),
    created on first use; later calls only update matrices and bounds, and
    OSQP warm starts from the previous solution.
    """

    _problems: dict = field(default_factory=dict)

    def solve(self, key: tuple, P, q, A, l, u, settings: dict) -> tuple[np.ndarray | None, str]:
        """Solve the QP of form ``key``, set up on first use and updated in place after."""
        problem = self._problems.get(key)
        if problem is None:
            self._problems[key] = _OsqpProblem(P, q, A, l, u, settings)
            problem = self._problems[key]
        return problem.solve(P, q, A, l, u)


def _solve_form(form, P, q, eq_rows, eq_rhs, lo, hi, params, workspace, ineq=None) -> tuple[np.ndarray | None, str]:
    n = q.size
    A = np.vstack([eq_rows, np.eye(n)])
    l, u = np.concatenate([eq_rhs, lo]), np.concatenate([eq_rhs, hi])
    if ineq is not None:
        A = np.vstack([A, ineq[0][None]])
        l, u = np.append(l, -np.inf), np.append(u, ineq[1])
    if workspace is None:
        return _qpsolvers_solve(P, q, A, l, u, params.osqp_settings, int(ineq is not None))
    return workspace.solve((form, n, eq_rows.shape[0], ineq is not None), P, q, A, l, u, params.osqp_settings)


def _check_inequality(ineq, n: int, lo: np.ndarray, hi: np.ndarray):
    """``(a (n,), b)`` finite, b raised to the box's smallest a^T du; None passes through."""
    if ineq is None:
        return None
    a, b = np.asarray(ineq[0], float), float(ineq[1])
    if a.shape != (n,) or not (np.all(np.isfinite(a)) and np.isfinite(b)):
        raise ValueError(f"inequality: expected a finite (a ({n},), b), got {ineq!r}")
    return a, max(b, float(np.sum(np.where(a > 0, a * lo, a * hi))))


def _usable(x: np.ndarray | None, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    if x is None or not np.all(np.isfinite(x)):
        return None
    return np.clip(x, lo, hi)


def _check_inputs(jac, u, dy, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    jac, u, dy = (np.asarray(a, dtype=float) for a in (jac, u, dy))
    if jac.ndim != 2 or u.shape != (jac.shape[1],) or dy.shape != (jac.shape[0],):
        raise ValueError(f"expected J (m, N), u (N,), dy (m,); got {jac.shape}, {u.shape}, {dy.shape}")
    if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(u)) and np.all(np.isfinite(dy))):
        raise ValueError("J, u and dy must be finite")
    slack = 1e-9 * params.u_max_kpa
    if np.any(u < -slack) or np.any(u > params.u_max_kpa + slack):
        raise ValueError(f"u_current {u.tolist()} lies outside [0, {params.u_max_kpa}] kPa")
    return jac, np.clip(u, 0.0, params.u_max_kpa), dy


def solve_ik(
    jacobian: np.ndarray,
    u_current: np.ndarray,
    dy_desired: np.ndarray,
    params: IKParams,
    workspace: OsqpWorkspace | None = None,
    inequality: tuple[np.ndarray, float] | None = None,
) -> IKResult:
    """Pressure step realising an image displacement (problem (1), fallback (2)).

    Parameters
    ----------
    jacobian : (m, N) float
        Image Jacobian (m = 2).
    u_current : (N,) float
        Current pressures, inside ``[0, u_max]``.
    dy_desired : (m,) float
        Desired image displacement.
    params : IKParams
    workspace : OsqpWorkspace, optional
        Reuse OSQP problems across calls (same results, less set-up time).
    inequality : (a (N,) float, b float), optional
        A further constraint ``a^T du <= b`` of both problems (module docstring).

    Returns
    -------
    IKResult

    Raises
    ------
    ValueError
        On bad shapes, non-finite inputs, or ``u_current`` outside the box.
    """
    jac, u, dy = _check_inputs(jacobian, u_current, dy_desired, params)
    lo, hi = step_bounds(u, params.u_max_kpa, params.du_max_kpa)
    ineq = _check_inequality(inequality, u.size, lo, hi)
    x = _closed_form(jac, dy, lo, hi, params)
    if x is not None and (ineq is None or ineq[0] @ x < ineq[1]):
        return _finish(jac, u, dy, x, params, "optimal", "closed_form")
    P, q = equality_qp(jac, params)
    x, solver_status = _solve_form("eq", P, q, jac, dy, lo, hi, params, workspace, ineq)
    du = _usable(x, lo, hi)
    status = "optimal"
    if du is None or np.linalg.norm(jac @ du - dy) > params.eq_tol:
        P, q = least_squares_qp(jac, dy, params)
        no_eq = (np.empty((0, u.size)), np.empty(0))
        x, solver_status = _solve_form("ls", P, q, *no_eq, lo, hi, params, workspace, ineq)
        du = _usable(x, lo, hi)
        status = "fallback_ls" if du is not None else "failed"
        logger.debug("IK equality infeasible; %s (solver: %s)", status, solver_status)
    if du is None:
        du = np.zeros_like(u)
    return _finish(jac, u, dy, du, params, status, solver_status)


def _closed_form(jac, dy, lo, hi, params) -> np.ndarray | None:
    """The solution of (1) when no bound is active: the KKT system
    [lam I, J^T; J, 0] [du; nu] = [-w 1; dy] (the module docstring's closed form). Returned
    only if J has full row rank and du lies strictly inside the box, in which case it is
    the unique optimum of the convex problem (1); otherwise None (OSQP handles it)."""
    m, n = jac.shape
    if np.linalg.matrix_rank(jac) < m:
        return None
    K = np.block([[params.lam * np.eye(n), jac.T], [jac, np.zeros((m, m))]])
    rhs = np.concatenate([np.full(n, -params.w), dy])
    du = np.linalg.solve(K, rhs)[:n]
    margin = 1e-9 * max(params.u_max_kpa, 1.0)
    if np.all(du > lo + margin) and np.all(du < hi - margin) and np.linalg.norm(jac @ du - dy) <= params.eq_tol:
        return du
    return None


def _finish(jac, u, dy, du, params, status, solver_status) -> IKResult:
    u_next = np.clip(u + du, 0.0, params.u_max_kpa)
    if not (np.all(u_next >= 0.0) and np.all(u_next <= params.u_max_kpa)):
        raise RuntimeError(f"IK produced a command outside [0, {params.u_max_kpa}] kPa: {u_next}")
    du = u_next - u
    residual = float(np.linalg.norm(jac @ du - dy))
    return IKResult(du=du, u_next=u_next, status=status, equality_residual=residual, solver_status=solver_status)
