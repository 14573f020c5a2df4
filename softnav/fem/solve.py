"""Quasi-static Newton-Raphson with load increments, automatic cut-back, tip pose and
exact pose sensitivities.

Convergence (tolerances in ``Solver``): the last increment (the requested load) converges
when, at the current state, the residual norm on the free dofs is below ``tol_force`` (N)
times max(1, |f_ext|) AND the Newton correction computed there is below
``tol_displacement_mm``; that last correction is applied, so with quadratic convergence
the remaining error is ~C |du|^2 (measured C ~ 0.8-5 /mm: <= ~5e-5 mm with the default
3e-3 mm, far below the 0.01 mm the sweep needs; see ``softnav.config.Solver``). The
intermediate increments only supply the start of the next one and are accepted loosely
(``Newton.INTERMEDIATE_RTOL``). A diverging or stalling increment is undone and halved; a
point that still fails is returned with ``converged=False`` and its residual, never as a
result.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from softnav.fem.kernels import kabsch
from softnav.fem.linsolve import DirectSolver
from softnav.fem.model import Model

log = logging.getLogger(__name__)


@dataclass
class TipPose:
    """position_mm : (3,); axis : (3,) unit; rotation : (3, 3); angles in degrees."""

    position_mm: np.ndarray
    axis: np.ndarray
    rotation: np.ndarray
    bending_deg: float
    steering_deg: float


@dataclass
class SolveResult:
    """One Newton solve at ``pressure_kpa`` (N,): convergence, iteration counts, the final
    residual norm, wall time (s), and, when asked for, the tip pose and its sensitivities."""

    pressure_kpa: np.ndarray
    converged: bool
    newton_iterations: int
    increments: int
    residual: float
    seconds: float
    pose: TipPose | None = None
    dpos_du: np.ndarray | None = None  # (3, N) mm/kPa
    daxis_du: np.ndarray | None = None  # (3, N) 1/kPa
    dpos_df: np.ndarray | None = None  # (3, 3) mm/N: the tip compliance (a TipLoad among the model's terms)
    daxis_df: np.ndarray | None = None  # (3, 3) 1/N
    timing: dict = field(default_factory=dict)
    message: str = ""


def tip_pose(model: Model, u: np.ndarray | None = None) -> TipPose:
    """Tip frame from the best-fit rotation of the tip face nodes (Kabsch)."""
    X = model.mesh.points[model.mesh.tip_nodes]
    u = model.u if u is None else u
    R, c = kabsch(X, X + u[model.mesh.tip_nodes])
    axis = R[:, 2]
    bend = math.degrees(math.acos(float(np.clip(axis[2], -1.0, 1.0))))
    steer = math.degrees(math.atan2(axis[1], axis[0])) if math.hypot(axis[0], axis[1]) > 1e-12 else 0.0
    return TipPose(c, axis, R, bend, steer)


class Newton:
    """Solves the model for a pressure vector, from the model's current state.

    Plain Newton-Raphson on the mixed (u, p, J_bar) system condensed to u (the cell
    pressures follow the linearised volume change, ``Model.advance``), one symmetric
    factorisation per iteration. Measured and rejected: reusing a factorisation for
    several residual-only iterations ("modified Newton"). The robot's lowest stiffness
    (the cantilever bending pair, ~2e-6 N/mm per unit mode, halved by gravity: the
    120 mm robot is at half its self-weight buckling length) changes by a large relative
    amount between iterates, so chord steps from a stale tangent overshoot along it; on
    the paper grid near 0 kPa they needed 25-27 iterations per point against 3-5.

    Why an increment takes many iterations (measured on the ci robot, 8739 dofs, from rest
    to [27.5, 0, 0] kPa in 8 increments, 768 fibre points): at every converged state ~400
    fibres are taut with strains of only 1e-8..1e-5 (the wrap is nearly inextensible:
    E A_f is ~5e4 times the wall's shear stiffness), ~350 are slack and a few lie in the
    1e-8 slack ramp. (1) The first iteration of an increment (plain Newton, the exact
    tangent at the new load) keeps the taut fibres' *linearised* strain change below ~4e-6, but
    the fibre directions rotate with the bending (|d t_perp| up to 0.034), so the second-
    order stretch |d t_perp|^2 / 2 overstretches them by up to ~5.7e-4 (and ~30-60 barely
    slack fibres become taut the same way): the residual jumps from ~0.27 N to ~40 N, all
    but ~4 N of it in the fibres. Not involved: the linearised pressure update
    (``Model.advance``; with the exact cell pressures after every step 74 iterations
    against 72), and the fibres' geometric stiffness (carrying a linearised fibre tension
    for it, as the cell pressure is carried: 72 -> 70 iterations). The next iteration removes the overstretch
    (40 -> ~2 N). (2) The remaining 4-6 iterations are the active set: the correction lands
    many taut fibres at strains of +-1e-7, 70-160 of them on the slack side; without their
    stiffness in the next tangent the step (|du| ~2-3 mm against ~0.5) overstretches
    30-60 of them again (residual back to 4-30 N), and the taut/slack flips die out
    only over 4-6 iterations (10-20 for a continuation point of the coarse sweep).
    Measured and rejected (from rest to [27.5, 0, 0] kPa): taking near-slack fibres as
    taut in the tangent of the first iteration (72 -> 71) or, with hysteresis, of later
    ones (105; always, a stall: a stiffness ~5e4 times too high converges at a rate ~1);
    a trust region on the largest fibre strain change (1e-3: 82, 2e-4: 244); a line
    search on the potential's slope r . du (stalls in the first increment); residual-
    norm backtracking (88-270). What works is not to pay (2) in every increment: the
    intermediate increments, whose states only start the next increment, are accepted as
    soon as the Newton correction is below ``INTERMEDIATE_RTOL`` of the increment's
    displacement (typically after the overshoot's correction, 2 iterations), and the
    increments grow by 1.5x as before; only the last one converges to the tolerances.
    And the first iteration of every increment takes its tangent at the load of the state
    it starts from (its residual at the new load): the tangent predictor of the load path,
    as the sweep's continuation uses, where the tangent at the new load carries the
    follower-pressure stiffness of a pressure the state is not yet inflated by (one extra
    residual-only assembly per increment). The result is the same equilibrium (against
    converging every increment, tip positions within 2e-11 mm and d(tip)/du within 2e-7
    relative on the ci robot, 2e-9 mm on the coarse sweep): from rest to [27.5, 0, 0] /
    [55, 0, 0] / [30, 30, 30] kPa 25 / 29 / 16 iterations against 72 / 85 / 32 (5.0 / 5.4 /
    3.2 s against 16.2 / 16.9 / 5.9 s). The intermediate acceptance alone gives 25 / 37 /
    17, the start-load tangent alone 59 iterations at [27.5, 0, 0]; a relative tolerance of
    0.01 instead of 0.05 27 / 44 / 19, a one-iteration intermediate increment 23 / 80 / 14,
    no 1.5x growth of the increments 29 / 30 / 21. Also measured and rejected: the energy
    line search (Armijo on the potential, with the pressure's work p V_chamber): 70 -> 442
    iterations on the coarse sweep's continuation points; a primal-dual active set on the
    fibres (active by the carried, linearised tension): 68-70 against 70; reusing the last
    factorisation for the first iteration of an increment (58 iterations / 51
    factorisations at [27.5, 0, 0] with every increment converged, a failure with the
    intermediate acceptance: that factorisation is of the overshoot state); one extra
    chord step per factorisation (Shamanskii; the residual grows after nearly all of them,
    so they are undone: 25 -> 25 iterations, 30 -> 47 assemblies).

    A continuation point of the coarse sweep (27.5 kPa steps; ``softnav.sweep.worker``)
    is one increment and keeps its 10-20 iterations: the tangent predictor inflates the
    newly pressurised chamber, whose wrap is slack (strains down to -4e-2) in the start
    state, to hoop strains of up to 0.2, and the corrections then creep along one
    direction (successive corrections parallel, cos 0.93-0.99, ~0.7x shorter each).
    Splitting the step into 2 or 4 intermediate increments: 75-92 against 69 iterations
    (5 continuation points); a taut tangent for the slack fibres in the predictor: 70-75;
    an oracle tangent with the solution's taut fibres: no convergence in 40; Aitken
    extrapolation of a creeping correction (applied as du / (1 - r) when it is parallel to
    the last one, cosine above c, and r = |du| / |du_prev| in a band): on the ci sweep's 15
    solved points 166 iterations plain, 286 with c = 0.9 and r in (0.3, 0.9), 168 with
    c = 0.98 and r in (0.5, 0.85).
    """

    #: An intermediate load increment is accepted when its Newton correction is below
    #: this fraction of the displacement accumulated in the increment (no force test).
    INTERMEDIATE_RTOL = 0.05
    #: The next increment is this much larger after one that converged in <= 4 iterations.
    GROWTH = 1.5

    def __init__(self, model: Model, backend: str | None = None):
        self.model = model
        self.backend = backend
        self.timing = {"assembly_s": 0.0, "factorisation_s": 0.0, "solve_s": 0.0}
        self.counts = {"assemblies": 0, "factorisations": 0}
        self.p_kpa = np.zeros(model.mesh.n_chambers)  # load state of the current solution
        self.gscale = 0.0
        self.linear = DirectSolver(backend, symmetric=model.symmetric)

    def _iterate(self, p_mpa, gscale, final: bool = True, start_load=None):
        """Newton iterations at a fixed load. A diverging iterate (J <= 0 in some cell) is
        detected as a non-finite residual and cut back by the caller, so numpy's
        floating-point warnings are silenced here."""
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return self._iterate_raw(p_mpa, gscale, final, start_load)

    def _iterate_raw(self, p_mpa, gscale, final: bool = True, start_load=None):
        """Converged when, at the current state u_n, the residual is below ``tol_force``
        and the Newton correction du_n = -K(u_n)^-1 r(u_n) is below ``tol_displacement_mm``;
        du_n is then applied, so the remaining error is second order in |du_n| (quadratic
        convergence). The factorisation of K(u_n) is kept for the sensitivities
        (``factorised_near_solution``): u_n differs from the returned state by |du_n|.
        Not ``final`` (an intermediate load increment): accepted once
        |du_n| < INTERMEDIATE_RTOL |u_n - u_0| (u_0 the increment's start), du_n applied.
        ``start_load`` (p_mpa, gscale) of the state the increment starts from: the first
        iteration's tangent is assembled at that load (its residual at the new one), the
        tangent predictor of the load path (see the class docstring)."""
        m, s = self.model, self.model.solver
        u0 = m.u.copy() if not final else None
        fext = np.linalg.norm(np.asarray(p_mpa)) + gscale
        rtol = s.tol_force * max(1.0, fext * 1e3)
        self.factorised_near_solution = False
        for it in range(s.max_newton):
            t0 = time.perf_counter()
            if it == 0 and start_load is not None:
                _, K, _loads = m.residual(*start_load)
                r, _, _loads = m.residual(p_mpa, gscale, tangent=False)  # same u: same _v, _g
                self.counts["assemblies"] += 1
            else:
                r, K, _loads = m.residual(p_mpa, gscale)
            t1 = time.perf_counter()
            self.timing["assembly_s"] += t1 - t0
            self.counts["assemblies"] += 1
            rn = float(np.linalg.norm(r))
            if not np.isfinite(rn):
                return False, it, rn
            self.linear.factorize(K)
            self.counts["factorisations"] += 1
            t2 = time.perf_counter()
            du = -self.linear.solve(r)
            t3 = time.perf_counter()
            self.timing["factorisation_s"] += t2 - t1
            self.timing["solve_s"] += t3 - t2
            un = float(np.linalg.norm(du))
            if not np.isfinite(un) or un > 1e3 * m.size_mm:
                return False, it + 1, rn
            if u0 is not None and it > 0 and un < self.INTERMEDIATE_RTOL * float(np.linalg.norm(m.u - u0)):
                m.advance(du)
                return True, it + 1, rn
            m.advance(du)
            if un < s.tol_displacement_mm and rn < rtol:
                self.factorised_near_solution = True  # self.linear holds K(u_n)
                return True, it + 1, rn
        return False, s.max_newton, rn

    def solve(self, p_kpa, increments: int | None = None, with_sensitivity: bool = False) -> SolveResult:
        """Load from the current state (self.p_kpa, self.gscale) to p_kpa with full gravity."""
        m, s = self.model, self.model.solver
        t0 = time.perf_counter()
        p_target = np.asarray(p_kpa, float)
        p_start, g_start = self.p_kpa.copy(), self.gscale
        n_inc = increments or s.increments
        lam, dlam = 0.0, 1.0 / n_inc
        total_it, n_done, residual = 0, 0, 0.0
        start_load = (p_start * 1e-3, g_start)  # the load of the last accepted state
        while lam < 1.0 - 1e-12:
            dlam = min(dlam, 1.0 - lam)
            ck = m.checkpoint()
            lam_try = lam + dlam
            p = (p_start + lam_try * (p_target - p_start)) * 1e-3
            g = g_start + lam_try * (1.0 - g_start)
            ok, it, residual = self._iterate(p, g, final=lam_try >= 1.0 - 1e-12, start_load=start_load)
            total_it += it
            if ok:
                lam, n_done = lam_try, n_done + 1
                start_load = (p, g)
                if it <= 4:
                    dlam *= self.GROWTH
            else:
                m.restore(ck)
                dlam *= 0.5
                log.debug("cut-back at lambda=%.4f to dlam=%.3g (residual %.3g)", lam, dlam, residual)
                if dlam < 1.0 / s.max_increments:
                    self.p_kpa = p_start + lam * (p_target - p_start)
                    self.gscale = g_start + lam * (1.0 - g_start)
                    return SolveResult(
                        p_target,
                        False,
                        total_it,
                        n_done,
                        residual,
                        time.perf_counter() - t0,
                        message=f"did not converge: stalled at load factor {lam:.4f}",
                        timing=dict(self.timing),
                    )
        self.p_kpa, self.gscale = p_target.copy(), 1.0
        res = SolveResult(p_target, True, total_it, n_done, residual, 0.0, pose=tip_pose(m), timing=dict(self.timing))
        if with_sensitivity:
            res.dpos_du, res.daxis_du = self.sensitivity()
            res.dpos_df, res.daxis_df = self.dpos_df, self.daxis_df
            res.residual = self.final_residual
        res.timing = dict(self.timing, **self.counts)
        res.seconds = time.perf_counter() - t0
        return res

    #: Relative residual to which the sensitivity systems are solved.
    SENSITIVITY_RTOL = 1e-9

    def sensitivity(self):
        """Exact d(tip position)/du and d(tip axis)/du (per kPa) at the converged state.

        K dU/dp_k = f_k (the chamber's unit-pressure follower load), with K and f_k
        assembled at the converged state. Solved with the factorisation of the last Newton
        iteration (whose state is within the last correction, < tol_displacement_mm, so
        it differs from K by ~1e-4 relative) plus iterative refinement on the exact K to a
        relative residual of SENSITIVITY_RTOL: one assembly and a few back-substitutions
        instead of another factorisation. If the refinement contracts by less than 10x
        per step, K itself is factorised. The pose derivative of the Kabsch fit is a
        central difference of the (cheap, smooth) fit along the linearised displacement,
        step 1e-3 kPa. Also returns dU/du (ndof, N) per kPa, the tangent predictor for
        continuation.
        """
        m = self.model
        t0 = time.perf_counter()
        r, K, loads = m.residual(self.p_kpa * 1e-3, self.gscale)
        self.counts["assemblies"] += 1
        self.final_residual = float(np.linalg.norm(r))  # at the returned state
        t1 = time.perf_counter()
        self.timing["assembly_s"] += t1 - t0
        N = len(loads)
        # and the unit loads of the model's extra terms (a tip force: per N)
        F = np.column_stack(loads + [f for t in m.terms if hasattr(t, "unit_loads") for f in t.unit_loads(m)])
        F[m._fixed] = 0.0
        fn = np.linalg.norm(F, axis=0)
        if not getattr(self, "factorised_near_solution", False):  # none of a nearby state held
            self.linear.factorize(K)
            self.counts["factorisations"] += 1
        X = self.linear.solve(F)
        prev = np.inf
        for _ in range(8):
            rel = float(np.max(np.linalg.norm(F - K @ X, axis=0) / fn))
            if rel < self.SENSITIVITY_RTOL:
                break
            if rel > 0.1 * prev:
                self.linear.factorize(K)  # the kept factorisation is too far from K
                self.counts["factorisations"] += 1
                X = self.linear.solve(F)
                break
            X += self.linear.solve(F - K @ X)
            prev = rel
        self.timing["factorisation_s"] += time.perf_counter() - t1
        dU = X.copy()
        dU[:, :N] *= 1e-3  # (ndof, N) per kPa, then per N
        dpos, dax = np.zeros((3, F.shape[1])), np.zeros((3, F.shape[1]))
        h = 1e-3
        for k in range(F.shape[1]):
            du = dU[:, k].reshape(-1, 3)
            pp, pm = tip_pose(m, m.u + h * du), tip_pose(m, m.u - h * du)
            dpos[:, k] = (pp.position_mm - pm.position_mm) / (2 * h)
            dax[:, k] = (pp.axis - pm.axis) / (2 * h)
        self.dU_dp = dU[:, :N]
        self.dpos_df = dpos[:, N:] if F.shape[1] > N else None
        self.daxis_df = dax[:, N:] if F.shape[1] > N else None
        return dpos[:, :N], dax[:, :N]


def reset_to_rest(model: Model) -> None:
    """Undeformed state (zero displacement and cell pressures)."""
    model.set_displacement(np.zeros_like(model.u))


def solve_from_rest(model: Model, p_kpa, increments: int | None = None, with_sensitivity=False) -> SolveResult:
    """Solve one pressure vector from the undeformed state (gravity and pressure ramped together)."""
    reset_to_rest(model)
    return Newton(model).solve(p_kpa, increments=increments, with_sensitivity=with_sensitivity)
