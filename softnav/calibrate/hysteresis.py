"""The play band of the body's hysteresis, fitted to the probe's sequence of held points.

The simulated robot (and, to first order, a silicone one) bends with the *effective*
pressure of a play operator of half-band h on each chamber's pressure
(:mod:`softnav.plant.hysteresis`): ``q_i = clip(q_{i-1}, p_i - h, p_i + h)`` from a vented
body (``q = 0``). Between two held probe points the pump moves every chamber
monotonically (slew-limited ramps), so the play state at a held point depends only on
the previous point's state and this point's pressure: the recursion over the points in
their probe order is exact. The probe's design approaches its points from random
directions per chamber and its returns approach every chamber from above
(docs/probe.md), so ``q - p`` takes both signs and h is observable.

The pairs (the default probe, ``probe.hysteresis_dip_kpa``): after each return one chamber
k dips and rises back, so the return and the rise are the same pressures with chamber k
approached from above (``q_k = p_k + h``) and from below (``q_k = p_k - h``), every other
chamber's play state unchanged. Their pose difference is ``-2 h dy/dp_k`` (plus
``dy/dp`` times the small difference of their measured pressures, taken off), whatever
the model's error at that pressure: :func:`fit_band_pairs` is the linear least-squares
band of these differences, with only the model's sensitivity ``dy/dp_k`` from the
calibrated model. This is what the calibration uses when the probe has pairs.

The measured need for the pairs (ci pipeline's probe, whose true band is 0.5 kPa): the
sequence fit below, over the 60 fit points of design and returns alone, found 0.066 +-
0.071 kPa, and 0.18 +- 0.12 with per-chamber pressure gain and offset corrections freed
beside it. The calibrated model's own error there (0.36 mm RMS, the chambers' geometry it
does not have) and the sensors' zero and gain errors are larger than the band's 0.1-0.2 mm
and correlate with the approach signs (the returns are all approached from above); with the
simulated robot's own map in place of the model and its true pressures the same fit gives
0.5005 kPa. The pairs difference the model's error out.

The sequence fit (no pairs; after the model's own fit, :func:`softnav.calibrate.fit.calibrate`): with the
calibrated model's predictions ``y(p_i)`` and their pressure sensitivities ``dy/dp``
(tracker frame, from the same FEM solves), the residuals of the fit points are
``y(p_i) + dy/dp (q_i(h) - p_i) - measured_i``, weighted as the main fit's. ``q - p`` is
piecewise linear in h (:func:`play_offsets` gives it and its derivative), so
Gauss-Newton on the one scalar converges in a few steps; the std is ``s^2 / (J^T J)``
with ``s^2`` the residual variance, as for the other parameters.

Both fits come after the FEM parameters' fit, which solves the model at the measured
pressures (one set of solves per evaluation; a band in that fit would move every
point's pressures with it). The price, measured on the paper probe: the model absorbs
part of the hysteresis into its parameters (its held-out prediction with the fitted
band's effective pressures applied afterwards is worse, 1.46 -> 1.58 mm, where the
robot's own map goes 0.88 -> 0.13 mm). The pairs' band does not depend on that fit; the
open loop with its inversion improves all the same (paper 2.55 -> 1.68 mm,
docs/calibration.md). Fitting the model at the pairs' effective pressures instead is on
branch ``ff-joint-band``, not measured on paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BandFit", "fit_band", "fit_band_pairs", "play_offsets"]

#: Gauss-Newton steps of the band fit (piecewise linear: 2-3 suffice)
MAX_STEPS = 8


def play_offsets(p: np.ndarray, half_band: float) -> tuple[np.ndarray, np.ndarray]:
    """(q - p, d(q - p)/dh), both (M, N), of the play operator of half-band ``half_band``
    run over the pressure sequence ``p`` (M, N) from ``q = 0``."""
    p = np.asarray(p, dtype=float)
    if p.ndim != 2:
        raise ValueError(f"p must have shape (M, N), got {p.shape}")
    h = float(half_band)
    q, dq = np.zeros(p.shape[1]), np.zeros(p.shape[1])
    delta, d_delta = np.zeros_like(p), np.zeros_like(p)
    for i, pi in enumerate(p):
        lo, hi = pi - h, pi + h
        dq = np.where(q < lo, -1.0, np.where(q > hi, 1.0, dq))
        q = np.clip(q, lo, hi)
        delta[i], d_delta[i] = q - pi, dq
    return delta, d_delta


@dataclass(frozen=True)
class BandFit:
    """The fitted full band ``band_kpa`` (2 h) and its ``std_kpa``; the weighted residual
    RMS of the fit points before (h = 0) and after; ``steps`` Gauss-Newton steps."""

    band_kpa: float
    std_kpa: float
    cost_before: float
    cost_after: float
    steps: int


def fit_band(p: np.ndarray, residual0: np.ndarray, dy_dp: np.ndarray, rows: np.ndarray, h0: float = 0.0) -> BandFit:
    """Least-squares half-band h >= 0 (see the module docstring).

    Parameters
    ----------
    p : (M, N) float
        Every held probe point's pressures, in probe order (the play's sequence).
    residual0 : (K, D) float
        Weighted residuals (prediction - measurement) of the fit points at h = 0.
    dy_dp : (K, D, N) float
        Weighted derivatives of the fit points' predictions w.r.t. their pressures.
    rows : (K,) int
        The fit points' rows in ``p``.
    """
    r0, J = np.asarray(residual0, float), np.asarray(dy_dp, float)
    rows = np.asarray(rows, int)
    if r0.shape[0] != len(rows) or J.shape[:2] != r0.shape:
        raise ValueError(f"residual0 {r0.shape}, dy_dp {J.shape} and rows {rows.shape} disagree")

    def res(h):
        delta, d_delta = play_offsets(p, h)
        r = r0 + np.einsum("kdn,kn->kd", J, delta[rows])
        g = np.einsum("kdn,kn->kd", J, d_delta[rows])
        return r.ravel(), g.ravel()

    h, steps = max(float(h0), 0.0), 0
    while steps < MAX_STEPS:
        steps += 1
        r, g = res(h)
        gg = float(g @ g)
        if gg <= 0.0:
            break
        h_new = max(h - float(g @ r) / gg, 0.0)
        done = abs(h_new - h) <= 1e-9 * max(1.0, h)
        h = h_new
        if done:
            break
    r, g = res(h)
    m = r.size
    s2 = float(r @ r) / max(m - 1, 1)
    gg = float(g @ g)
    std_h = float(np.sqrt(s2 / gg)) if gg > 0 else float("inf")
    r_before, _ = res(0.0)
    return BandFit(2.0 * h, 2.0 * std_h, float(np.sqrt(np.mean(r_before**2))), float(np.sqrt(np.mean(r**2))), steps)


def fit_band_pairs(diff: np.ndarray, jk: np.ndarray) -> BandFit:
    """Least-squares full band ``b`` of the pairs' model ``diff = -b jk`` (module docstring).

    Parameters
    ----------
    diff : (K, D) float
        Weighted pose differences rise - return of K pairs, the measured pressure
        difference's first-order effect taken off.
    jk : (K, D) float
        Weighted sensitivity of the pose to the dipped chamber's pressure at each pair.
    """
    diff, jk = np.asarray(diff, float), np.asarray(jk, float)
    if diff.shape != jk.shape or diff.ndim != 2 or not len(diff):
        raise ValueError(f"diff {diff.shape} and jk {jk.shape}: need the same (K, D), K >= 1")
    gg = float(np.sum(jk * jk))
    if not gg > 0:
        raise ValueError("fit_band_pairs: the pairs' sensitivities are all zero")
    band = -float(np.sum(jk * diff)) / gg
    r = diff + band * jk
    s2 = float(np.sum(r * r)) / max(r.size - 1, 1)
    return BandFit(band, float(np.sqrt(s2 / gg)), float(np.sqrt(np.mean(diff**2))), float(np.sqrt(np.mean(r**2))), 1)
