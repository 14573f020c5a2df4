"""The least-squares fit of the FEM model to probe data (``softnav calibrate``).

Residuals per fit point i: (predicted - measured tip position) / position_sigma_mm (3)
and (predicted - measured tip axis) / axis_sigma (rad) (3), both in the tracker frame.
Solved by ``scipy.optimize.least_squares`` (method "trf", the trust-region reflective
method, with wide bounds: MINPACK's LM with ``x_scale='jac'`` was tried first and its
first trial step overflowed exp(x) along a weakly observed direction) with the exact
Jacobian of :mod:`softnav.calibrate.forward`, starting from the nominal FEM parameters and
the closed-form rigid registration of the nominal model's tip poses onto the measured ones
(Kabsch, refined with the coil offset). Each residual evaluation computes the Jacobian too
(one extra assembly, factorisation and a few back-substitutions per point); it is cached
by x.

The noise model and the prior (:func:`calibrate`): the least-squares fit above with the
priors below (stage 1, to a relative change of :data:`STAGE1_TOL`) gives the residuals
from which :func:`softnav.calibrate.noise.fit_noise` estimates the tracker's white noise
and the model's own error (a discrepancy correlated over the
pressure workspace); stage 2 refits with the residuals whitened by that covariance and,
with ``calibrate.registration_prior``, the lab's measured registration as a Gaussian prior
(a MAP estimate). Uncertainty: cov(x) = (J~^T J~ + Lambda)^-1 at the stage-2 solution, J~
the whitened Jacobian, Lambda the prior's precision, propagated linearly to the reported
quantities; correlations from the same matrix. A free parameter whose correlation with
another exceeds ``calibrate.max_correlation`` is held (at its prior mean, else its
initial value) and stage 2 repeated, until none does.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from softnav.calibrate import rigid
from softnav.calibrate.forward import Forward, ParallelForward, Prediction
from softnav.calibrate.hysteresis import BandFit, fit_band, fit_band_pairs
from softnav.calibrate.noise import NoiseModel, fit_noise
from softnav.calibrate.params import DEG, Layout
from softnav.config import Config, RegistrationPrior
from softnav.errors import InputError

log = logging.getLogger(__name__)

AnyForward = Forward | ParallelForward

#: relative change of the cost and of x at which the fit stops: on the ci and paper data
#: the last evaluations at scipy's 1e-8 changed the fit RMS in the fourth digit only
#: (0.078 mm three times running), each costing a full set of solves
FTOL = 1e-6
#: stage 1 only gives the residuals of the noise model and the start of stage 2: on the ci
#: probe with pressure offsets free its fit RMS stayed at 0.259 mm from the 5th to the 9th
#: evaluation at FTOL
STAGE1_TOL = 1e-3

__all__ = ["Calibration", "ProbeSet", "calibrate", "probe_set", "rms_mm", "split"]


#: probe phases of the hysteresis pairs (softnav.control.probe.dip_and_rise)
PAIR_PHASES = ("dip", "rise")


@dataclass
class Sequence:
    """Every held point of probe.h5 in probe order: ``pressure_kpa`` (S, N), ``phase`` (S,),
    the measured ``position_mm`` and unit ``axis`` (S, 3; NaN where not ``usable``)."""

    pressure_kpa: np.ndarray
    phase: np.ndarray
    position_mm: np.ndarray
    axis: np.ndarray
    usable: np.ndarray


@dataclass
class ProbeSet:
    """The usable probe points: ``pressure_kpa`` (M, N) measured, ``position_mm`` and
    ``axis`` (M, 3) measured in the tracker frame, ``rows`` (M,) their rows in probe.h5,
    ``truth`` the injected truth (or None), and the true robot-frame poses (NaN if unknown).
    ``sequence_kpa`` (S, N): every held point of probe.h5 in probe order (settled or not;
    the measured pressures, the command where a reading is missing), the sequence the
    body's hysteresis ran through (:mod:`softnav.calibrate.hysteresis`), and ``sequence``
    the same points' phases and measured poses (the hysteresis pairs); None: unknown."""

    pressure_kpa: np.ndarray
    position_mm: np.ndarray
    axis: np.ndarray
    rows: np.ndarray
    truth: dict | None = None
    true_position_mm: np.ndarray | None = None
    sequence_kpa: np.ndarray | None = None
    sequence: Sequence | None = None


def probe_set(cfg: Config, data, path="probe.h5") -> ProbeSet:
    """The points of ``data`` (:class:`softnav.io.schema.ProbeData`) usable for ``cfg``;
    InputError (one line) for a probe of another robot or too few points."""
    import json

    n, umax = cfg.robot.geometry.n_chambers, cfg.robot.u_max_kpa
    a = data.attrs
    if int(a.get("n_chambers", -1)) != n:
        raise InputError(f"{path}: n_chambers = {a.get('n_chambers')}, but the config's robot has {n} chambers")
    if abs(float(a.get("u_max_kpa", umax)) - umax) > 1e-9 * umax:
        raise InputError(f"{path}: u_max_kpa = {a.get('u_max_kpa')}, but the config's robot.u_max_kpa = {umax}")
    pts = data.points
    p, x, ax = (np.asarray(pts[k], float) for k in ("pressure_kpa", "tip_position_mm", "tip_axis"))
    ok = np.all(np.isfinite(p), 1) & np.all(np.isfinite(x), 1) & np.all(np.isfinite(ax), 1)
    settled = np.asarray(pts["settled"]).astype(bool)
    if cfg.calibrate.settled_only:
        ok &= settled
    # the hysteresis pairs' dip and rise points (softnav.control.probe) are for the band
    # only (softnav.calibrate.hysteresis): the FEM fit solves the design and return points
    phase = np.asarray(pts["phase"]).astype(str)
    pair = np.isin(phase, PAIR_PHASES)
    fit_ok = ok & ~pair
    if np.any(p[ok] < -0.05 * umax) or np.any(p[ok] > 1.05 * umax):
        raise InputError(f"{path}: pressure_kpa outside [0, u_max_kpa = {umax}] (a probe of another robot?)")
    rows = np.flatnonzero(fit_ok)
    truth = None
    if a.get("truth"):
        try:
            truth = json.loads(str(a["truth"]))
        except ValueError:
            raise InputError(f"{path}: attribute truth is not JSON") from None
    if truth is None and a.get("true_deviations_json"):
        truth = rig_truth(str(a["true_deviations_json"]), path)
    tp = np.asarray(pts["true_tip_position_mm"], float)[rows]
    # the rows are the held points in the order they were held (softnav.control.probe)
    seq = np.clip(np.where(np.isfinite(p), p, np.asarray(pts["command_kpa"], float)), 0.0, None)
    unit = np.where(ok[:, None], ax / np.where(ok, np.linalg.norm(ax, axis=1), 1.0)[:, None], np.nan)
    return ProbeSet(
        np.clip(p[rows], 0.0, None),
        x[rows],
        ax[rows] / np.linalg.norm(ax[rows], axis=1, keepdims=True),
        rows,
        truth,
        tp if np.all(np.isfinite(tp)) else None,
        seq,
        Sequence(seq, phase, np.where(ok[:, None], x, np.nan), unit, ok),
    )


def rig_truth(text: str, path="probe.h5") -> dict | None:
    """The calibration's quantities in the simulated rig's truth (probe.h5's
    ``true_deviations_json``, :func:`softnav.plant.deviations.truth_record`): the composite
    tracker-from-robot-base transform as a rotation vector (deg) and translation (mm), the
    coil offset, and the small-strain shear modulus of the robot's law (mu0 = 2 (C10 + C01)
    for Mooney-Rivlin and Yeoh, mu for Neo-Hooke). None when the rig had no deviations."""
    import json

    from scipy.spatial.transform import Rotation

    try:
        rec = json.loads(text)
    except ValueError:
        raise InputError(f"{path}: attribute true_deviations_json is not JSON") from None
    out: dict = {}
    tfr = rec.get("tracker_from_robot")
    if tfr is not None:
        w = Rotation.from_matrix(np.asarray(tfr["rotation"], float)).as_rotvec(degrees=True)
        out.update({f"rotation_{a}_deg": float(v) for a, v in zip("xyz", w)})
        out.update({f"translation_{a}_mm": float(v) for a, v in zip("xyz", tfr["translation_mm"])})
        out["coil_offset_mm"] = float(rec.get("coil_offset_mm", 0.0))
    if rec.get("hysteresis_kpa") is not None:
        out["hysteresis_band_kpa"] = float(rec["hysteresis_kpa"])
    m = (rec.get("robot") or {}).get("material")
    if m:
        law = m.get("law", "neo_hooke")
        mu0 = (
            m.get("shear_modulus_mpa")
            if law == "neo_hooke"
            else 2.0 * ((m.get("c10_mpa") or 0) + (m.get("c01_mpa") or 0))
        )
        if mu0:  # the name calibration.json gives it: Neo-Hooke's mu, the other laws' mu0
            out["shear_modulus_mpa"] = out["initial_shear_modulus_mpa"] = float(mu0)
    # the pump's sensor zero errors (reading = gain p + offset - zero, the zero its last TARE
    # took): the model's chamber k is loaded by g_k (p_measured - b_k), so the offsets b_k it
    # should find are what the sensors read at atmosphere, the offset less the tare's zero
    offsets = rec.get("sensor_offset_kpa") or ()
    zero = rec.get("sensor_zero_kpa") or [0.0] * len(offsets)
    for k, (b, z) in enumerate(zip(offsets, zero)):
        out[f"offset_{k + 1}_kpa"] = float(b) - float(z)
    g = (rec.get("robot") or {}).get("geometry")
    if g:  # each chamber's absolute geometry (GEOM_KEYS), fabrication deviations included
        from softnav.calibrate.params import GEOM_KEYS, geometry_vector
        from softnav.config import Geometry

        G = geometry_vector(Geometry.model_validate(g))
        for k in range(len(G)):
            out.update({f"chamber_{k + 1}_{key}": float(v) for key, v in zip(GEOM_KEYS, G[k])})
    return out or None


def split(m: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(fit, held-out) indices of m points: round(fraction m) held out, drawn with ``seed``."""
    perm = np.random.default_rng(seed).permutation(m)
    k = round(fraction * m)
    return np.sort(perm[k:]), np.sort(perm[:k])


def rms_mm(pred: np.ndarray, meas: np.ndarray) -> float:
    """RMS over points of the 3-D position error (mm)."""
    return float(np.sqrt(np.mean(np.sum((pred - meas) ** 2, axis=1))))


def rms_deg(pred: np.ndarray, meas: np.ndarray) -> float:
    """RMS over points of the angle between unit axes (deg)."""
    c = np.clip(np.sum(pred * meas, axis=1) / np.linalg.norm(pred, axis=1), -1.0, 1.0)
    return float(np.sqrt(np.mean(np.degrees(np.arccos(c)) ** 2)))


@dataclass
class Calibration:
    """The result of :func:`calibrate` (physical vectors P, predictions, statistics)."""

    layout: Layout
    P_initial: np.ndarray
    P_final: np.ndarray
    x: np.ndarray
    cov_x: np.ndarray
    fit_idx: np.ndarray
    hold_idx: np.ndarray
    before: Prediction
    after: Prediction
    rms: dict
    evaluations: int
    seconds: float
    message: str
    quantities: list = field(default_factory=list)
    cov_q: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    registered_only: dict = field(default_factory=dict)
    #: the play band (calibrate.hysteresis), fitted after the model, and the held-out
    #: position RMS without and with it
    band: tuple[BandFit, dict] | None = None
    #: the noise model of stage 2 (None: white noise scaled by the stage-1 Birge ratio)
    noise: NoiseModel | None = None
    #: sqrt of the stage-1 reduced chi-square |r|^2 / (m - n) (the weighted residuals' scale)
    birge_ratio: float = 1.0
    #: free coordinates held for want of identifiability: (name, correlated with, r, held x)
    held: list = field(default_factory=list)
    #: calibrate.registration_prior (the lab's registration), None without one
    prior: RegistrationPrior | None = None
    #: (position_sigma_mm, axis_sigma_deg, u_max_kpa): the weights' units
    units: tuple = (1.0, 1.0, 1.0)
    #: the estimates (P_final less the nuisances of calibrate.stiffness_model_sd and
    #: chamber_angle_sd_deg, which the model keeps: it has neither error); reported
    P_estimate: np.ndarray | None = None

    @property
    def P_reported(self) -> np.ndarray:
        """The physical vector whose quantities calibration.json reports."""
        return self.P_final if self.P_estimate is None else self.P_estimate

    def corr(self) -> np.ndarray:
        """(q, q) correlation matrix of the reported parameters (from ``cov_q``)."""
        s = np.sqrt(np.clip(np.diag(self.cov_q), 1e-300, None))
        return self.cov_q / np.outer(s, s)


class _Problem:
    """Residual and Jacobian of the fit points, cached by x."""

    def __init__(self, layout: Layout, fwd: AnyForward, data: ProbeSet, fit_idx, cfg: Config, progress):
        self.layout, self.fwd, self.data, self.idx = layout, fwd, data, fit_idx
        self.sp = cfg.calibrate.position_sigma_mm
        self.sa = cfg.calibrate.axis_sigma_deg * DEG
        self.progress = progress
        self.cache: tuple | None = None
        self.evaluations = 0

    def _eval(self, x):
        if self.cache is not None and np.array_equal(self.cache[0], x):
            return self.cache[1], self.cache[2]
        L = self.layout
        P, D = L.P(x), L.dP_dx(x)
        pr = self.fwd.evaluate(P, D, self.idx)
        self.evaluations += 1
        mp, ma = self.data.position_mm[self.idx], self.data.axis[self.idx]
        rp, ra = (pr.position_mm - mp) / self.sp, (pr.axis - ma) / self.sa
        r = np.hstack([rp, ra]).ravel()
        J = np.concatenate([pr.dpos / self.sp, pr.daxis / self.sa], axis=1).reshape(-1, L.size)
        if not np.all(pr.converged):
            r, J = np.where(np.isfinite(r), r, 1e3), np.nan_to_num(J)
        self.cache = (x.copy(), r, J)
        if self.progress:
            ok = pr.converged
            self.progress(
                f"calibrate: evaluation {self.evaluations}, fit RMS {rms_mm(pr.position_mm[ok], mp[ok]):.3f} mm, "
                f"axis {rms_deg(pr.axis[ok], ma[ok]):.3f} deg"
            )
        return r, J


def _stats(pred: Prediction, data: ProbeSet, idx) -> tuple[float, float]:
    return rms_mm(pred.position_mm[idx], data.position_mm[idx]), rms_deg(pred.axis[idx], data.axis[idx])


def registration_only(pred: Prediction, data: ProbeSet, fit_idx, hold_idx) -> tuple[np.ndarray, dict]:
    """The nominal model with only a rigid registration (and coil offset) fitted to the
    fit points: what registration alone achieves (a fairer 'before' than identity)."""
    from scipy.optimize import least_squares

    from softnav.calibrate.forward import predict_registered

    c, a = pred.centre_mm, pred.axis_base

    def res(q):
        pos, ax = predict_registered(c[fit_idx], a[fit_idx], q)
        return np.hstack([(pos - data.position_mm[fit_idx]).ravel(), 10.0 * (ax - data.axis[fit_idx]).ravel()])

    w0, t0 = rigid.fit_rigid(c[fit_idx], data.position_mm[fit_idx])
    sol = least_squares(res, np.concatenate([w0, t0, [0.0]]), method="lm")
    pos, _ = predict_registered(c, a, sol.x)
    return sol.x, {
        "fit": rms_mm(pos[fit_idx], data.position_mm[fit_idx]),
        "held_out": rms_mm(pos[hold_idx], data.position_mm[hold_idx]) if len(hold_idx) else None,
    }


def _start_and_bounds(L: Layout, q_reg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x0 (the nominal FEM parameters, the registration of :func:`registration_only`) and
    the trust bounds: moduli within a factor 3, gain contrasts within a factor 2, the
    registration within 20 deg / 50 mm / 20 mm of its start, pressure offsets within 5 kPa (far outside any plausible
    correction; they only keep a wild trial step from solving a nonsensical robot)."""
    x0, lo, hi = np.zeros(L.size), np.zeros(L.size), np.zeros(L.size)
    r = L.n_fem
    for i, (name, kind, idx, _) in enumerate(L.blocks):
        j = idx[0]
        if name.startswith("offset_"):  # pressure offsets, kPa
            lo[i], hi[i] = -5.0, 5.0
        elif kind == "deg":
            x0[i] = (q_reg[j - r] - L.P0[j]) / DEG
            lo[i], hi[i] = x0[i] - 20.0, x0[i] + 20.0
        elif kind == "lin1":
            x0[i] = q_reg[j - r] - L.P0[j]
            span = 20.0 if name == "coil_offset_mm" else 50.0
            lo[i], hi[i] = x0[i] - span, x0[i] + span
        elif kind == "contrast":
            lo[i], hi[i] = -np.log(2.0), np.log(2.0)
        elif kind in ("geo", "geocontrast"):  # chamber geometry, mm or deg: moulding errors are tenths
            lo[i], hi[i] = -0.5, 0.5
        elif kind == "log":
            lo[i], hi[i] = -np.log(3.0), np.log(3.0)
        else:
            lo[i], hi[i] = -10.0, 10.0
    return x0, lo, hi


def calibrate(
    cfg: Config, data: ProbeSet, progress: Callable[[str], None] | None = None, discrepancy: bool = True
) -> Calibration:
    """Fit the free parameters of ``cfg.calibrate`` to ``data``; see the module docstring.
    ``discrepancy`` False: stage 2 with white noise at the stage-1 Birge ratio (the noise
    model before the model-form term; kept to measure what the term changes). The probe
    points are solved by a :class:`softnav.calibrate.forward.ParallelForward`."""
    with contextlib.ExitStack() as stack:
        forward = lambda: stack.enter_context(ParallelForward(cfg, data.pressure_kpa))
        return _calibrate(cfg, data, progress, discrepancy, forward)


def _calibrate(cfg: Config, data: ProbeSet, progress, discrepancy: bool, forward) -> Calibration:
    t0 = time.perf_counter()
    c = cfg.calibrate
    L = Layout.from_config(cfg)
    fit_idx, hold_idx = split(len(data.pressure_kpa), c.holdout_fraction, c.seed)
    need = max(int(np.ceil(c.min_points * L.size)), 1)
    if len(fit_idx) < need:
        raise InputError(
            f"probe: {len(fit_idx)} fit points (of {len(data.pressure_kpa)} usable, holdout_fraction = "
            f"{c.holdout_fraction}) for {L.size} free parameters: need at least {need} (calibrate.min_points)"
        )
    fwd = forward()
    x0 = np.zeros(L.size)
    if progress:
        progress(f"calibrate: solving the nominal model at {len(data.pressure_kpa)} probe points")
    before = fwd.evaluate(L.P(x0), with_shapes=True, progress=progress)
    if not np.all(before.converged):
        bad = int(np.flatnonzero(~before.converged)[0])
        raise InputError(
            f"probe: the nominal model does not converge at point {data.rows[bad]} ({data.pressure_kpa[bad]} kPa)"
        )
    if progress:
        progress(
            f"calibrate: {len(fit_idx)} fit + {len(hold_idx)} held-out points, "
            f"{L.size} parameters ({', '.join(L.x_names)})"
        )
    prob = _Problem(L, fwd, data, fit_idx, cfg, progress)
    q_reg, registered = registration_only(before, data, fit_idx, hold_idx)
    noise, held, birge, cov_x = None, [], 1.0, np.zeros((0, 0))
    if L.size:
        xs, lo, hi = _start_and_bounds(L, q_reg)
        prior = registration_prior(L, c)
        # stage 1: the residuals weighted by the nominal sigmas, with the priors (without
        # them the zero errors and the tilt share a flat valley the optimiser crawls along)
        x1, _, _, message = _map_solve(
            prob,
            np.eye(6 * len(fit_idx)),
            xs,
            np.arange(L.size),
            prior_arrays(prior, L.size),
            (lo, hi),
            c.max_evaluations,
            [],
            STAGE1_TOL,
        )
        noise, birge, W = noise_model(prob, x1, data.pressure_kpa[fit_idx] / cfg.robot.u_max_kpa, discrepancy)
        if progress and noise is not None:
            progress(f"calibrate: noise model {noise_summary(noise, cfg)}")
        x, x_eff, cov_x, held, message2 = map_fit(prob, W, prior, x1, lo, hi, c, progress, nuisances(L, c))
        message = f"{message}; stage 2: {message2}"
    else:
        x, x_eff, message = x0, x0, "no free parameters"
    n = L.size
    P = L.P(x_eff)  # the model's parameters (with the nuisances); x: the estimates reported
    after = fwd.evaluate(P, with_shapes=True)
    band = hysteresis_band(cfg, fwd, data, P, after, fit_idx, hold_idx) if c.hysteresis else None
    names, A = L.quantities()
    D = L.dP_dx(x)
    cov_q = A @ D @ cov_x @ D.T @ A.T if n else np.zeros((len(names), len(names)))
    fb, fba = _stats(before, data, fit_idx)
    fa, faa = _stats(after, data, fit_idx)
    rms: dict[str, float | None] = {
        "fit_before": fb,
        "fit_after": fa,
        "fit_axis_before_deg": fba,
        "fit_axis_after_deg": faa,
    }
    if len(hold_idx):
        hb, hba = _stats(before, data, hold_idx)
        ha, haa = _stats(after, data, hold_idx)
        rms.update(held_out_before=hb, held_out_after=ha, held_out_axis_before_deg=hba, held_out_axis_after_deg=haa)
    else:
        rms.update(held_out_before=None, held_out_after=None)
    return Calibration(
        L,
        L.P0.copy(),
        P,
        x,
        cov_x,
        fit_idx,
        hold_idx,
        before,
        after,
        rms,
        prob.evaluations,
        time.perf_counter() - t0,
        message,
        names,
        cov_q,
        registered,
        band,
        noise,
        birge,
        held,
        c.registration_prior,
        (c.position_sigma_mm, c.axis_sigma_deg, cfg.robot.u_max_kpa),
        L.P(x),
    )


def noise_model(prob: _Problem, x: np.ndarray, u_fit: np.ndarray, discrepancy: bool):
    """(noise model or None, Birge ratio, the residuals' whitener W) from the stage-1
    residuals at ``x``; without ``discrepancy`` W = I / Birge ratio."""
    r, J = prob._eval(x)
    birge = float(np.sqrt(float(r @ r) / max(len(r) - J.shape[1], 1)))
    if not discrepancy:
        return None, birge, np.eye(len(r)) / birge
    noise = fit_noise(r, J, u_fit)
    return noise, birge, noise.whitener(u_fit)


def noise_summary(noise: NoiseModel, cfg: Config) -> str:
    """One line: the noise model in physical units."""
    d = noise_physical(noise, cfg)
    return (
        f"position white {d['position_white_mm']:.3f} mm + model {d['position_model_mm']:.3f} mm, axis white "
        f"{d['axis_white_deg']:.3f} deg + model {d['axis_model_deg']:.3f} deg, length {d['length_kpa']:.1f} kPa"
    )


def noise_physical(noise: NoiseModel, cfg: Config) -> dict:
    """The noise model's standard deviations per channel in mm and deg, its length scale in kPa."""
    sp, sa = cfg.calibrate.position_sigma_mm, cfg.calibrate.axis_sigma_deg
    return {
        "position_white_mm": float(np.sqrt(noise.white[0]) * sp),
        "position_model_mm": float(np.sqrt(noise.discrepancy[0]) * sp),
        "axis_white_deg": float(np.sqrt(noise.white[1]) * sa),
        "axis_model_deg": float(np.sqrt(noise.discrepancy[1]) * sa),
        "length_kpa": float(noise.length * cfg.robot.u_max_kpa),
    }


@dataclass(frozen=True)
class Prior:
    """A Gaussian prior on some free coordinates: indices into x, mean and sd in x's units."""

    index: np.ndarray
    mean: np.ndarray
    sd: np.ndarray


def registration_prior(L: Layout, c) -> Prior:
    """The prior of ``calibrate.registration_prior`` on the free registration coordinates
    (x in deg for the rotation vector, mm for the translation; relative to the config's
    starting registration P0) and of ``calibrate.pressure_offset_sd_kpa`` on the free
    pressure offsets (mean 0 kPa). Empty without either."""
    rp = c.registration_prior
    idx, mean, sd = [], [], []
    if c.pressure_offset_sd_kpa is not None:
        for i, (name, _, pidx, _) in enumerate(L.blocks):
            if name.startswith("offset_"):
                idx.append(i)
                mean.append(0.0 - L.P0[pidx[0]])
                sd.append(c.pressure_offset_sd_kpa)
    if rp is not None:
        r = L.n_fem
        for i, (name, kind, pidx, _) in enumerate(L.blocks):
            j = pidx[0] - r
            if kind == "deg" and 0 <= j < 3:
                idx.append(i)
                mean.append(rp.rotation_deg[j] - L.P0[pidx[0]] / DEG)
                sd.append(rp.rotation_sd_deg)
            elif name.startswith("translation_") and 3 <= j < 6:
                idx.append(i)
                mean.append(rp.translation_mm[j - 3] - L.P0[pidx[0]])
                sd.append(rp.translation_sd_mm)
    return Prior(np.array(idx, int), np.array(mean, float), np.array(sd, float))


def nuisances(L: Layout, c) -> list[tuple[int, float]]:
    """Errors the model does not have that act on the tip poses exactly as one free
    coordinate does, each (index into x, prior sd in x's units): the model's stiffness
    error (``calibrate.stiffness_model_sd``; a common scale of the moduli, on the log shear
    modulus or C10) and the chambers' mean angular placement (``calibrate.chamber_angle_sd_deg``;
    a rotation of every chamber about the axis, on the registration's rotation z)."""
    out = []
    for i, (name, kind, pidx, _) in enumerate(L.blocks):
        if c.stiffness_model_sd and kind == "log" and pidx[0] == 0:
            out.append((i, float(c.stiffness_model_sd)))
        if c.chamber_angle_sd_deg and name == "rotation_z_deg":
            out.append((i, float(c.chamber_angle_sd_deg)))
    return out


def prior_arrays(prior: Prior, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(has a prior (n,) bool, mean (n,), sd (n,)) over the n coordinates of x."""
    has_prior = np.zeros(n, bool)
    has_prior[prior.index] = True
    pmean, psd = np.zeros(n), np.ones(n)
    pmean[prior.index], psd[prior.index] = prior.mean, prior.sd
    return has_prior, pmean, psd


def map_fit(prob: _Problem, W: np.ndarray, prior: Prior, x: np.ndarray, lo, hi, c, progress, nuis=()):
    """Stage 2: minimise |W r(x + sum_k delta_k e_jk)|^2 + |(x_prior - mean) / sd|^2 +
    sum_k (delta_k / sd_k)^2 from ``x`` (``nuis``: the nuisances of :func:`nuisances`,
    marginalised), holding any coordinate whose posterior |correlation| with another
    exceeds ``c.max_correlation`` (the one without a prior, else the later; at its prior
    mean, else 0). Returns (x, the effective x the model predicts with (x plus the
    nuisances), cov_x (n, n) marginal, held [(name, other, r, x held)], the message)."""
    names = prob.layout.x_names
    n = len(x)
    free = np.ones(n, bool)
    has_prior, pmean, psd = prior_arrays(prior, n)
    held: list = []
    while free.any():
        f = np.flatnonzero(free)
        nu = [(j, sd) for j, sd in nuis if free[j]]
        x, x_eff, Jf, message = _map_solve(prob, W, x, f, (has_prior, pmean, psd), (lo, hi), prob_budget(c), nu)
        cov_f = np.linalg.pinv(Jf.T @ Jf)[: len(f), : len(f)]
        cov_x = np.zeros((n, n))
        cov_x[np.ix_(f, f)] = cov_f
        s = np.sqrt(np.clip(np.diag(cov_f), 1e-300, None))
        R = cov_f / np.outer(s, s)
        np.fill_diagonal(R, 0.0)
        if np.abs(R).max() <= c.max_correlation:
            return x, x_eff, cov_x, held, message
        a, b = np.unravel_index(np.argmax(np.abs(R)), R.shape)
        i, j = f[a], f[b]
        k = j if has_prior[i] == has_prior[j] else (j if has_prior[i] else i)
        other, r_ab = (i if k == j else j), float(R[a, b])
        x = x.copy()
        x[k] = pmean[k] if has_prior[k] else 0.0
        free[k] = False
        held.append((names[k], names[other], r_ab, float(x[k])))
        if progress:
            progress(f"calibrate: {names[k]} not identifiable (r = {r_ab:.3f} with {names[other]}): held at {x[k]:.4g}")
    return x, x, np.zeros((n, n)), held, "every parameter held"


def _map_solve(prob, W, x, f, prior: tuple, bounds: tuple, budget: int, nu: list, tol: float = FTOL):
    """One stage-2 solve over the coordinates ``f`` of x (the others fixed) and the
    nuisances ``nu``: (x, x + nuisances, the whitened and prior-augmented Jacobian at the
    solution (columns f, then the nuisances), the optimiser's message)."""
    from scipy.optimize import least_squares

    has_prior, pmean, psd = prior
    pi = np.flatnonzero(has_prior[f])  # positions within f of the prior coordinates
    base = x.copy()
    nj = np.array([j for j, _ in nu], int)
    nsd = np.array([sd for _, sd in nu], float)
    nf = len(f)

    def split(z):
        xx = base.copy()
        xx[f] = z[:nf]
        eff = xx.copy()
        np.add.at(eff, nj, z[nf:])
        return xx, eff

    def res(z):
        _, eff = split(z)
        r, _ = prob._eval(eff)
        return np.concatenate([W @ r, (z[:nf][pi] - pmean[f][pi]) / psd[f][pi], z[nf:] / nsd])

    def jac(z):
        _, eff = split(z)
        _, J = prob._eval(eff)
        Pr = np.zeros((len(pi), nf + len(nj)))
        Pr[np.arange(len(pi)), pi] = 1.0 / psd[f][pi]
        Pn = np.zeros((len(nj), nf + len(nj)))
        Pn[np.arange(len(nj)), nf + np.arange(len(nj))] = 1.0 / nsd
        return np.vstack([W @ np.hstack([J[:, f], J[:, nj]]), Pr, Pn])

    big = np.full(len(nj), np.inf)
    lo = np.concatenate([bounds[0][f], -big])
    hi = np.concatenate([bounds[1][f], big])
    z0 = np.concatenate([np.clip(x[f], lo[:nf] + 1e-12, hi[:nf] - 1e-12), np.zeros(len(nj))])
    sol = least_squares(res, z0, jac=jac, bounds=(lo, hi), method="trf", max_nfev=budget, ftol=tol, xtol=tol)
    xx, eff = split(sol.x)
    return xx, eff, jac(sol.x), str(sol.message)


def prob_budget(c) -> int:
    """Model evaluations allowed to one stage-2 solve: it starts at the stage-1 solution,
    where the model is close to linear."""
    return min(c.max_evaluations, 8)


def hysteresis_band(cfg: Config, fwd: AnyForward, data: ProbeSet, P: np.ndarray, after: Prediction, fit_idx, hold_idx):
    """The play band fitted to the fit points given the calibrated model P
    (:mod:`softnav.calibrate.hysteresis`), and the held-out position RMS (mm) of the model
    without and with the fitted band's effective pressures. The pressure sensitivities of
    the predictions are minus those w.r.t. the chambers' pressure offsets (chamber k is
    loaded by g_k (p_k - b_k)), from one more set of warm-started solves. None without the
    probe's sequence."""
    from softnav.calibrate.hysteresis import play_offsets

    if data.sequence_kpa is None or not len(fit_idx):
        return None
    n = cfg.robot.geometry.n_chambers
    D = np.zeros((len(P), n))
    D[6 + n + np.arange(n), np.arange(n)] = 1.0  # the offsets b_k in the physical vector
    every = np.arange(len(data.pressure_kpa))
    sens = fwd.evaluate(P, D, every)
    dpos_dp, dax_dp = -sens.dpos, -sens.daxis
    sp, sa = cfg.calibrate.position_sigma_mm, cfg.calibrate.axis_sigma_deg * DEG
    ok = after.converged & sens.converged
    idx = np.asarray(fit_idx)[ok[fit_idx]]
    r0 = np.hstack([(after.position_mm[idx] - data.position_mm[idx]) / sp, (after.axis[idx] - data.axis[idx]) / sa])
    J = np.concatenate([dpos_dp[idx] / sp, dax_dp[idx] / sa], axis=1)
    pairs = hysteresis_pairs(data, ok, dpos_dp, dax_dp, sp, sa)
    band = fit_band_pairs(*pairs) if pairs is not None else fit_band(data.sequence_kpa, r0, J, data.rows[idx])
    held = np.asarray(hold_idx)[ok[hold_idx]]
    held_rms: dict[str, float | None] = {"without": None, "with_band": None}
    held_rms["pairs"] = 0 if pairs is None else len(pairs[0])
    if len(held):
        delta, _ = play_offsets(data.sequence_kpa, 0.5 * max(band.band_kpa, 0.0))
        corrected = after.position_mm[held] + np.einsum("mdn,mn->md", dpos_dp[held], delta[data.rows[held]])
        held_rms.update(
            without=rms_mm(after.position_mm[held], data.position_mm[held]),
            with_band=rms_mm(corrected, data.position_mm[held]),
        )
    return band, held_rms


def hysteresis_pairs(data: ProbeSet, ok, dpos_dp, dax_dp, sp: float, sa: float):
    """(diff (K, 6), jk (K, 6)) of the probe's hysteresis pairs (return, dip, rise; see
    :mod:`softnav.calibrate.hysteresis`), weighted as the fit's residuals, with the
    calibrated model's pressure sensitivities at the return point; None without pairs.
    The dipped chamber is the one the dip lowered most."""
    seq = data.sequence
    if seq is None:
        return None
    where = {int(r): i for i, r in enumerate(data.rows)}  # probe row -> point of the fit set
    diffs, jks = [], []
    for s in range(2, len(seq.phase)):
        if tuple(seq.phase[s - 2 : s + 1]) != ("return", "dip", "rise") or not seq.usable[s - 2 : s + 1].all():
            continue
        i = where.get(s - 2)
        if i is None or not ok[i]:
            continue
        p = seq.pressure_kpa
        k = int(np.argmax(p[s - 2] - p[s - 1]))
        J = np.vstack([dpos_dp[i] / sp, dax_dp[i] / sa])  # (6, N)
        dy = np.concatenate([(seq.position_mm[s] - seq.position_mm[s - 2]) / sp, (seq.axis[s] - seq.axis[s - 2]) / sa])
        diffs.append(dy - J @ (p[s] - p[s - 2]))
        jks.append(J[:, k])
    return (np.array(diffs), np.array(jks)) if diffs else None
