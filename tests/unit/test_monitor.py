"""The host's tracker checker (softnav.control.monitor): each test statistic against its
closed form, with readings made here (a linear model, Gaussian noise)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.stats import chi2

from softnav.control.monitor import MonitorParams, PoseChecks, PoseFault, TrackerMonitor

DT = 0.02
Z = np.array([0.0, 0.0, 1.0])


class _Pose:
    def __init__(self, p, t, n=Z):
        self.position_mm, self.axis, self.t_s = np.asarray(p, float), np.asarray(n, float), float(t)


def _model(u):
    """A linear forward map: 1 mm of x per kPa of chamber 0."""
    return np.array([float(u[0]), 0.0, 60.0]), Z


def _monitor(noise=0.5, model_error=1.0, motion_error=0.0, gate=4.0, window=25, frozen=10, model=_model, clock=0.25):
    checks = PoseChecks(DT, 3, 400.0, 600.0, 5.0, 3.0, clock)
    params = MonitorParams(noise, model_error, motion_error, gate, window, frozen, 25.0, 1.0)
    return TrackerMonitor(checks, params, model)


def _run(mon, positions, pressures, start=0):
    """Feed the readings; the index of the one that raised, and its PoseFault (or None)."""
    for k, (p, u) in enumerate(zip(positions, pressures), start):
        try:
            mon.check(_Pose(p, k * DT), u, k * DT)
        except PoseFault as exc:
            return k, exc
    return None, None


def test_frozen_statistic_is_the_chi_square_of_a_tracker_at_rest():
    """For a tracker at rest with per-reading 3-D RMS s, S = sum |y_i - mean|^2 over F readings
    is (s^2 / 3) chi2(3 (F - 1)): its simulated 1 % and 50 % quantiles match scipy's; 20000
    windows of noise never fall below the floor, F identical readings always do."""
    rng = np.random.default_rng(1)
    s, f = 0.5, 10
    y = rng.normal(0.0, s / math.sqrt(3), (20000, f, 3))
    stat = np.sum((y - y.mean(axis=1, keepdims=True)) ** 2, axis=(1, 2)) / (s**2 / 3)
    for q in (0.01, 0.5):
        assert np.quantile(stat, q) == pytest.approx(chi2.ppf(q, 3 * (f - 1)), rel=0.03)
    prm = MonitorParams(s, 1.0, 0.0, 4.0, 25, f, 25.0, 1.0)
    assert stat.min() * s**2 / 3 > prm.frozen_floor
    mon = _monitor(model=None)
    k, exc = _run(mon, [[1.0, 2.0, 60.0]] * 30, [np.zeros(3)] * 30)
    assert k == f - 1 and exc.status == "tracker_frozen" and "identical" in str(exc)


def test_innovation_gate_is_g_times_the_combined_rms():
    """gate = g sqrt(s_m^2 + s_n^2) = 4 sqrt(1 + 0.25) = 4.47 mm: an offset of 4.4 mm passes,
    4.6 mm stops the run at that reading."""
    gate = 4.0 * math.hypot(1.0, 0.5)
    rng = np.random.default_rng(2)
    u = np.linspace(0.0, 30.0, 60)[:, None] * np.ones(3)
    noise = rng.normal(0.0, 0.01, (60, 3))  # readings that are not frozen
    for offset, stops in ((gate - 0.1, False), (gate + 0.1, True)):
        y = np.array([_model(ui)[0] for ui in u]) + noise
        y[40:, 1] += offset
        k, exc = _run(_monitor(motion_error=1.0), y, u)  # no innovation_drift stop (limit >= the move)
        assert (k == 40 and exc.status == "innovation") if stops else k is None, (offset, k, exc)


def test_drift_stops_when_the_window_mean_crosses_the_noise_limit():
    """A ramp of v = 10 mm/s from reading k0 on, a moving model and no model error allowance:
    the mean of the last A = 5 readings leads the mean W back by v dt (n - (A - 1) / 2) after n
    forged readings, the limit is g s_n sqrt(2 / A) = 1.265 mm, so the stop comes at
    n* = ceil(limit / (v dt) + (A - 1) / 2) = 9 readings (0.18 s)."""
    v, k0, a = 10.0, 60, 5
    limit = 4.0 * 0.5 * math.sqrt(2.0 / a)
    n_star = math.ceil(limit / (v * DT) + (a - 1) / 2)
    u = np.arange(150)[:, None] * 0.2 * np.ones(3)  # the model moves 0.2 mm per reading
    y = np.array([_model(ui)[0] for ui in u])
    y[k0:, 1] += v * DT * np.arange(1, 150 - k0 + 1)
    k, exc = _run(_monitor(model_error=5.0), y, u)
    assert exc is not None and exc.status == "innovation_drift" and k - k0 + 1 == n_star == 9, (k, exc)


def test_model_motion_allowance_scales_the_limit_with_the_predicted_motion():
    """A plant moving 20 % less than the model (a stiffer robot): the innovation change is
    0.2 |dh| = 2.5 mm per window, the limit 1.265 mm + e |dh|: it passes with e = 0.25 (4.39 mm)
    and stops with e = 0.05 (1.89 mm)."""
    u = np.arange(120)[:, None] * 0.5 * np.ones(3)  # 0.5 mm per reading: |dh| = 12.5 mm per window
    y = np.array([0.8 * _model(ui)[0] + [0.0, 0.0, 12.0] for ui in u])
    assert _run(_monitor(model_error=50.0, motion_error=0.25), y, u)[0] is None
    _, exc = _run(_monitor(model_error=50.0, motion_error=0.05), y, u)
    assert exc is not None and exc.status == "innovation_drift"


def test_clock_jumps_and_a_clock_running_apart_are_refused():
    """Tracker and host clocks: a step of 0.24 s extra passes a 0.25 s tolerance, 0.26 s does
    not; an offset creeping 0.01 s per reading is refused once it exceeds the tolerance plus
    1000 ppm of the elapsed time (here after 26 readings)."""
    for extra, stops in ((0.24, False), (0.26, True)):
        c = PoseChecks(DT, 3, 400.0, 600.0, 5.0, 3.0, 0.25)
        c.check(_Pose([0, 0, 60], 0.0), 0.0)
        try:
            c.check(_Pose([0, 0, 60], DT + extra), DT)
            assert not stops
        except PoseFault as exc:
            assert stops and exc.status == "clock_jump"
    c = PoseChecks(DT, 3, 400.0, 600.0, 5.0, 3.0, 0.25)
    k, stop = _run_clock(c)
    # 0.01 k > 0.25 + 1e-3 * 0.02 k  ->  k > 25.005
    assert stop == "clock_jump" and k == 26


def _run_clock(c):
    for k in range(100):
        try:
            c.check(_Pose([0, 0, 60], k * (DT + 0.01)), k * DT)
        except PoseFault as exc:
            return k, exc.status
    return None, None


def test_tracking_error_supervisor_needs_the_error_to_stay_above():
    """max_error 25 mm for 1 s: 1.0 s above (with a dip below at 0.5 s restarting it) stops
    only at 1.5 s; NaN (no pointing) counts as above."""
    mon = _monitor()
    for k in range(100):
        t = k * DT
        err = 10.0 if abs(t - 0.5) < 1e-9 else (math.nan if k % 7 == 0 else 30.0)
        try:
            mon.error(t, err)
        except PoseFault as exc:
            assert exc.status == "tracking_error" and t == pytest.approx(1.52)
            break
    else:
        pytest.fail("no stop")


def test_monitor_keys_are_validated(ci_config):
    """A clock tolerance within the retry budget, a window of fewer than 5 readings, a gate
    below 3: each refused with the key named."""
    from softnav.config import Config
    from softnav.errors import ConfigError

    data = ci_config.model_dump()
    for key, value, words in (
        ("clock_tolerance_s", 0.1, "must exceed timeout_s * (1 + retries)"),
        ("innovation_window_s", 0.05, "fewer than 5 readings"),
        ("innovation_gate", 2.0, "innovation_gate"),
        ("frozen_readings", 2, "frozen_readings"),
    ):
        bad = {**data, "track": {**data["track"], key: value}}
        with pytest.raises((ConfigError, ValueError), match=re.escape(words)):
            Config.model_validate(bad)
