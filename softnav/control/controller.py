"""One control iteration: camera, pointing, joystick, local Jacobian, QP step (paper Sec. III).

:meth:`Controller.step` maps the current state (pressures, measured tip pose)
and the next trajectory point to a pressure command.  It performs no I/O:
transport, logging of runs and timing belong to the caller.

Step outcome (``StepResult.status``):

* ``"ok"`` -- the equality-constrained QP was solved (``J du = dy``);
* ``"fallback_ls"`` -- dy was out of reach; the least-squares step was taken;
* ``"ik_failed"`` -- both QPs failed; the command holds;
* ``"fov_failed"`` -- too few neighbours even at ``fov_max_deg``; holds;
* ``"no_pointing"`` -- the tip axis does not meet S; holds;
* ``"singular_frame"`` -- tip axis within 1e-6 of -e_z; holds.

A held command is ``u_current`` (``du = 0``).  Every command lies in ``[0, u_max]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import get_args

import numpy as np

from softnav.config import Controller as _ControllerSection
from softnav.config import JacobianMode
from softnav.control.camera import project_points
from softnav.control.fov import select_neighbours
from softnav.control.ik import IKParams, OsqpWorkspace, solve_ik
from softnav.control.jacobian import (
    analytic_jacobian,
    fit_jacobian,
    interpolate_compliance,
    interpolate_sensitivities,
)
from softnav.control.load_estimate import wall_force_row
from softnav.control.operator import feedforward_command, joystick_command
from softnav.geometry.cavity import Cavity
from softnav.geometry.frames import tip_frames
from softnav.lookup.table import SampleTable

JACOBIAN_MODES: tuple[str, ...] = get_args(JacobianMode)


def _default(name: str):
    """The default of ``controller.<name>`` in the config model."""
    return _ControllerSection.model_fields[name].default


@dataclass(frozen=True)
class ControllerParams:
    """Gains, limits and options of the controller (units in the names).

    Attributes
    ----------
    u_max_kpa : float
        Pressure upper bound (lower bound 0).
    fov_half_angle_deg, fov_widen_factor, fov_max_deg : float
        Kinematic FOV cone: initial half-angle, growth per retry, largest half-angle.
    h_min : int or None
        Neighbours required (default N + 2; must exceed N).
    pressure_radius_kpa : float or None
        Also require ``|u_j - u| <= r`` for neighbours.
    qp_lambda, qp_w, ls_mu : float
        IK weights, see :mod:`softnav.control.ik`.
    du_max_kpa : float or None
        Per-chamber step cap.
    gain : float
        Operator gain.
    step_cap : float
        Largest |dy| per step (image units).
    focal_mm : float
        Focal length of the virtual camera (1: normalised image plane).
    jacobian : {"fitted", "analytic", "fem_async", "online"}
        Least-squares fit on FOV neighbours, or chain rule on sensitivities: interpolated
        from the table (analytic), from the background full FEM (fem_async) or from the
        reduced model solved at the current pressures (online; the Controller's
        ``sensitivities`` provider).
    sensitivity_k : int
        Neighbours in pressure space for the sensitivity interpolation of a table of no
        sweep layout (else the table's Hermite interpolant, ``table.pose_map``).
    eq_tol : float
        Accepted equality residual of the QP (image units).
    reuse_solver : bool
        Keep OSQP problems between steps (fast path) instead of qpsolvers per call.
    feedforward : bool
        Reference feedforward (:func:`softnav.control.operator.feedforward_command`) when
        :meth:`Controller.step` is given the current target as well.
    """

    u_max_kpa: float
    # the defaults of the config-carried fields are the config's own (one place, softnav.config)
    fov_half_angle_deg: float = _default("fov_half_angle_deg")
    fov_widen_factor: float = _default("fov_widen_factor")
    fov_max_deg: float = _default("fov_max_deg")
    h_min: int | None = _default("h_min")
    pressure_radius_kpa: float | None = _default("pressure_radius_kpa")
    qp_lambda: float = _default("qp_lambda")
    qp_w: float = _default("qp_w")
    ls_mu: float = 1e-6
    du_max_kpa: float | None = _default("du_max_kpa")
    gain: float = _default("gain")
    step_cap: float = _default("step_cap")
    focal_mm: float = 1.0
    jacobian: str = _default("jacobian")
    sensitivity_k: int = _default("sensitivity_k")
    eq_tol: float = 1e-6
    reuse_solver: bool = True
    feedforward: bool = _default("feedforward")

    def __post_init__(self) -> None:
        positive = ("u_max_kpa", "fov_half_angle_deg", "fov_max_deg", "gain", "step_cap", "focal_mm")
        for name in positive:
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"ControllerParams.{name} must be finite and > 0, got {value!r}")
        if not (self.fov_half_angle_deg <= self.fov_max_deg < 90.0):
            raise ValueError(
                f"need fov_half_angle_deg <= fov_max_deg < 90, got {self.fov_half_angle_deg}, {self.fov_max_deg}"
            )
        if not np.isfinite(self.fov_widen_factor) or self.fov_widen_factor < 1.0:
            raise ValueError(f"ControllerParams.fov_widen_factor must be >= 1, got {self.fov_widen_factor!r}")
        r = self.pressure_radius_kpa
        if r is not None and (not np.isfinite(r) or r <= 0.0):
            raise ValueError(f"ControllerParams.pressure_radius_kpa must be None or finite and > 0, got {r!r}")
        if self.jacobian not in JACOBIAN_MODES:
            raise ValueError(f"ControllerParams.jacobian must be one of {JACOBIAN_MODES}, got {self.jacobian!r}")
        if self.sensitivity_k < 1:
            raise ValueError(f"ControllerParams.sensitivity_k must be >= 1, got {self.sensitivity_k!r}")
        self.ik_params()  # validates the IK weights

    def ik_params(self) -> IKParams:
        """The IK subset of the parameters."""
        return IKParams(
            u_max_kpa=self.u_max_kpa,
            lam=self.qp_lambda,
            w=self.qp_w,
            du_max_kpa=self.du_max_kpa,
            mu=self.ls_mu,
            eq_tol=self.eq_tol,
        )


@dataclass(frozen=True)
class StepResult:
    """Outcome of one control step (see the module docstring for ``status``).

    Attributes
    ----------
    u_command : (N,) float
    du : (N,) float
    status : str
    reason : str
        Human-readable detail for a hold; empty otherwise.
    n_neighbours : int
        FOV neighbours used (fitted) or sensitivity samples blended (analytic).
    fov_deg_used : float
        Half-angle used (NaN for the analytic Jacobian or before the FOV stage).
    jacobian : (2, N) float
        NaN when not computed.
    cond : float
    residual_rms : float
        Fit residual (image units; 0 for the analytic Jacobian).
    rank : int
    qp_status : str
        ``"optimal" | "fallback_ls" | "failed"`` or ``""`` when no QP ran.
    solver_status : str
    equality_residual : float
    pointing : (3,) float
        Current pointing point on S (NaN if none).
    dy_desired : (2,) float
    """

    u_command: np.ndarray
    du: np.ndarray
    status: str
    reason: str
    n_neighbours: int
    fov_deg_used: float
    jacobian: np.ndarray
    cond: float
    residual_rms: float
    rank: int
    qp_status: str
    solver_status: str
    equality_residual: float
    pointing: np.ndarray
    dy_desired: np.ndarray


@dataclass(frozen=True)
class _Linearisation:
    jacobian: np.ndarray
    cond: float
    residual_rms: float
    rank: int
    n_neighbours: int
    fov_deg: float
    reason: str = ""


def _vector(value, size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite ({size},) vector, got shape {arr.shape}")
    return arr


class Controller:
    """FEM-lookup visual-servo controller of an N-chamber soft robot.

    Parameters
    ----------
    table : SampleTable
    cavity : Cavity
        The surface S the table's targeting points lie on.
    params : ControllerParams
    sensitivities : callable, optional
        ``sensitivities(u) -> (dpos_du (3, N), daxis_du (3, N)) | None``: tip sensitivities
        at the pressures ``u`` from a live model (``jacobian: fem_async``,
        :class:`softnav.control.async_fem.AsyncFemSensitivities`; ``jacobian: online``,
        :class:`softnav.control.online.OnlineRomSensitivities`); None, or a None result,
        falls back to the table's interpolated sensitivities.

    Raises
    ------
    ValueError
        If ``h_min <= N``, the table has no valid targets, or the analytic
        Jacobian is requested from a table without sensitivities.
    """

    def __init__(self, table: SampleTable, cavity: Cavity, params: ControllerParams, sensitivities=None) -> None:
        self.table, self.cavity = table, cavity
        self.sensitivities = sensitivities
        self.params = params
        n = table.n_chambers
        self.h_min = self.params.h_min if self.params.h_min is not None else n + 2
        if self.h_min <= n:
            raise ValueError(f"h_min must exceed the number of chambers N={n}, got {self.h_min}")
        if table.valid_index.size == 0:
            raise ValueError("table has no valid targeting points")
        if self.params.jacobian in ("analytic", "fem_async") and not table.has_sensitivities:
            raise ValueError(f"jacobian={self.params.jacobian!r} needs a table with dpos_du and daxis_du")
        self._ik = self.params.ik_params()
        self._workspace = OsqpWorkspace() if self.params.reuse_solver else None
        _ = table.target_tree, table.pressure_tree  # build the KD-trees once, up front

    def step(
        self,
        u_current: np.ndarray,
        tip_position: np.ndarray,
        tip_axis: np.ndarray,
        target_next: np.ndarray,
        target_now: np.ndarray | None = None,
        wall=None,
    ) -> StepResult:
        """One control iteration.

        Parameters
        ----------
        u_current : (N,) float
            Pressures now applied (kPa), inside ``[0, u_max]``.
        tip_position : (3,) float
            Measured tip position (mm).
        tip_axis : (3,) float
            Measured tip axis (normalised here).
        target_next : (3,) float
            Next trajectory point on S (mm).
        target_now : (3,) float, optional
            The trajectory point the robot should point at now. With it and
            ``params.feedforward`` the operator commands the reference's own motion plus
            the feedback term (``dy = dy_ref + gain * e``); without it the paper's
            ``dy = gain * y(target_next)``.
        wall : softnav.control.load_estimate.WallLimit, optional
            A detected contact: the QP keeps the wall's predicted push below its limit
            (:func:`softnav.control.load_estimate.wall_force_row`, with the tip
            sensitivities and compliance at ``u_current``).

        Returns
        -------
        StepResult
        """
        u = _vector(u_current, self.table.n_chambers, "u_current")
        p = _vector(tip_position, 3, "tip_position")
        target = _vector(target_next, 3, "target_next")
        axis = _vector(tip_axis, 3, "tip_axis")
        if np.any(u < 0.0) or np.any(u > self.params.u_max_kpa):
            raise ValueError(f"u_current {u.tolist()} lies outside [0, {self.params.u_max_kpa}] kPa")
        rotations, singular = tip_frames(axis[None])
        if singular[0]:
            return self._hold(u, "singular_frame", "tip axis within 1e-6 of -e_z (180 deg bending)")
        rot = rotations[0]
        axis = rot[:, 2]
        hits = self.cavity.intersect(p, axis)
        if not hits.hit[0]:
            return self._hold(u, "no_pointing", "tip axis does not meet the cavity surface")
        pointing = hits.points[0]
        prm = self.params
        if prm.feedforward and target_now is not None:
            now = _vector(target_now, 3, "target_now")
            dy = feedforward_command(now, target, p, rot, prm.gain, prm.step_cap, prm.focal_mm)
        else:
            dy = joystick_command(target, p, rot, prm.gain, prm.step_cap, prm.focal_mm)
        lin = self._linearise(u, p, rot, pointing, hits.normal[0])
        if lin.reason:
            return self._hold(u, "fov_failed", lin.reason, pointing, dy, lin)
        ik = solve_ik(lin.jacobian, u, dy, self._ik, self._workspace, self._wall_row(u, wall))
        status = {"optimal": "ok", "fallback_ls": "fallback_ls"}.get(ik.status, "ik_failed")
        return StepResult(
            u_command=ik.u_next,
            du=ik.du,
            status=status,
            reason="",
            n_neighbours=lin.n_neighbours,
            fov_deg_used=lin.fov_deg,
            jacobian=lin.jacobian,
            cond=lin.cond,
            residual_rms=lin.residual_rms,
            rank=lin.rank,
            qp_status=ik.status,
            solver_status=ik.solver_status,
            equality_residual=ik.equality_residual,
            pointing=pointing,
            dy_desired=dy,
        )

    def _wall_row(self, u, wall):
        """The QP row of a detected contact's force limit (None without one)."""
        if wall is None:
            return None
        live = self.sensitivities(u) if self.sensitivities is not None else None
        dpos = live[0] if live is not None else interpolate_sensitivities(self.table, u, self.params.sensitivity_k)[0]
        compliance = interpolate_compliance(self.table, u, self.params.sensitivity_k)[0]
        return wall_force_row(dpos, compliance, wall)

    def _linearise(self, u, p, rot, pointing, normal) -> _Linearisation:
        if self.params.jacobian in ("analytic", "fem_async", "online"):
            return self._analytic(u, p, rot, pointing, normal)
        return self._fitted(u, p, rot)

    def _fitted(self, u, p, rot) -> _Linearisation:
        prm = self.params
        sel = select_neighbours(
            self.table,
            p,
            rot[:, 2],
            u,
            prm.fov_half_angle_deg,
            self.h_min,
            prm.fov_widen_factor,
            prm.fov_max_deg,
            prm.pressure_radius_kpa,
        )
        if not sel.ok:
            return _Linearisation(
                np.full((2, u.size), np.nan), np.nan, np.nan, 0, sel.indices.size, sel.alpha_deg, sel.reason
            )
        image, _ = project_points(self.table.target_point_mm[sel.indices], p, rot, prm.focal_mm)
        du = self.table.pressure_kpa[sel.indices] - u
        fit = fit_jacobian(image, du)
        return _Linearisation(fit.jacobian, fit.cond, fit.residual_rms, fit.rank, sel.indices.size, sel.alpha_deg)

    def _analytic(self, u, p, rot, pointing, normal) -> _Linearisation:
        live = self.sensitivities(u) if self.sensitivities is not None else None
        if live is not None:
            dpos, daxis = live
        elif self.table.has_sensitivities:
            dpos, daxis = interpolate_sensitivities(self.table, u, self.params.sensitivity_k)
        else:  # online, before the reduced model's first success, on a table without them
            n = u.size
            return _Linearisation(np.full((2, n), np.nan), np.nan, np.nan, 0, 0, np.nan, "no sensitivities yet")
        jac = analytic_jacobian(dpos, daxis, p, rot[:, 2], pointing, rot, normal, self.params.focal_mm)
        sv = np.linalg.svd(jac, compute_uv=False)
        rank = int(np.sum(sv > sv[0] * 1e-12)) if sv[0] > 0 else 0
        cond = float(sv[0] / sv[-1]) if rank == sv.size else float("inf")
        online = live is not None and self.params.jacobian == "online"  # no table samples used
        k = 0 if online else min(self.params.sensitivity_k, self.table.n_samples)
        return _Linearisation(jac, cond, 0.0, rank, k, float("nan"))

    def hold(self, u_current: np.ndarray, status: str, reason: str) -> StepResult:
        """The result of not acting: ``u_current`` held, with ``status`` and ``reason``."""
        return self._hold(_vector(u_current, self.table.n_chambers, "u_current"), status, reason)

    def _hold(self, u, status, reason, pointing=None, dy=None, lin: _Linearisation | None = None) -> StepResult:
        n = u.size
        return StepResult(
            u_command=u.copy(),
            du=np.zeros(n),
            status=status,
            reason=reason,
            n_neighbours=lin.n_neighbours if lin else 0,
            fov_deg_used=lin.fov_deg if lin else float("nan"),
            jacobian=np.full((2, n), np.nan),
            cond=float("nan"),
            residual_rms=float("nan"),
            rank=0,
            qp_status="",
            solver_status="",
            equality_residual=float("nan"),
            pointing=np.full(3, np.nan) if pointing is None else pointing,
            dy_desired=np.full(2, np.nan) if dy is None else dy,
        )


def controller_params(cfg, **overrides) -> ControllerParams:
    """:class:`ControllerParams` of a config: the ``controller`` section plus ``robot.u_max_kpa``.

    Parameters
    ----------
    cfg : softnav.config.Config
    **overrides
        Fields not in the config section (``focal_mm``, ``ls_mu``,
        ``eq_tol``, ``reuse_solver``), or replacements for testing.

    Raises
    ------
    softnav.errors.ConfigError
        If the combination is invalid (e.g. an unknown Jacobian mode, fov_half_angle_deg > fov_max_deg);
        the message names the ``controller.`` key.
    """
    from softnav.errors import ConfigError

    fields = {**cfg.controller.model_dump(), "u_max_kpa": float(cfg.robot.u_max_kpa), **overrides}
    fields.pop("online_budget_s", None)  # the track stage's wiring of the online model, not the step's
    fields.pop("load_estimation", None)  # the loop's (softnav.control.load_estimate), not the step's
    fields.pop("max_contact_force_n", None)
    try:
        return ControllerParams(**fields)
    except ValueError as exc:
        raise ConfigError(f"controller: {exc}".replace("ControllerParams.", "controller.")) from None
