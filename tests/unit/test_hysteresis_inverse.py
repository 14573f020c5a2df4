"""The play band: the feedforward's inverse play operator against the plant's play operator
(softnav.plant.hysteresis, the independent reference), the probe recursion of
softnav.calibrate.hysteresis against the plant's stateful operator, and the band fit
recovering a known band from synthetic data."""

from __future__ import annotations

import numpy as np
import pytest

from softnav.calibrate.hysteresis import fit_band, play_offsets
from softnav.control.openloop import InversePlay
from softnav.plant.hysteresis import PlayHysteresis, play

BAND = 0.5


def test_inverse_play_then_play_returns_the_target_through_reversals():
    """q* rises, reverses, holds, falls and rises again in 3 chambers with different
    phases: the plant's play fed with the inverse's commands outputs q* exactly, where the
    uncompensated command lags by the half band after each reversal."""
    t = np.linspace(0.0, 4.0 * np.pi, 400)
    target = 20.0 + 10.0 * np.sin(t[:, None] + np.array([0.0, 1.0, 2.5]))
    target[150:170] = target[150]  # a hold: the inverse keeps its last direction
    inverse = InversePlay(3, BAND)
    plant, raw = PlayHysteresis(3, BAND), PlayHysteresis(3, BAND)
    # the vented body starts at q = 0; the first targets are reached from below
    out = np.array([plant.update(inverse(q)) for q in target])
    lag = np.array([raw.update(q) for q in target])
    np.testing.assert_allclose(out, target, atol=1e-12)
    assert np.abs(lag - target).max() == pytest.approx(0.5 * BAND, rel=1e-6)
    # the command jumps by the full band at each reversal of a chamber
    cmd = np.array([InversePlay(3, BAND)(q) for q in target[:1]])
    assert cmd[0] == pytest.approx(target[0] + 0.5 * BAND)


def test_inverse_play_single_reversal_by_hand():
    inv = InversePlay(1, 1.0)
    q = np.array([[2.0], [3.0], [3.0], [2.5], [2.0], [2.4]])
    p = np.array([inv(x) for x in q])[:, 0]
    # rising: +0.5; hold: keeps +0.5; falling: -0.5; rising again: +0.5
    np.testing.assert_allclose(p, [2.5, 3.5, 3.5, 2.0, 1.5, 2.9])
    state = np.zeros(1)
    for x, pk in zip(q[:, 0], p):
        state = play(state, np.array([pk]), 0.5)
        assert state[0] == pytest.approx(x)


def test_inverse_play_rejects_bad_input():
    with pytest.raises(ValueError):
        InversePlay(3, -0.1)
    with pytest.raises(ValueError):
        InversePlay(3, 0.5)(np.zeros(2))


def test_play_offsets_match_the_plant_operator_and_finite_differences():
    rng = np.random.default_rng(4)
    p = rng.uniform(0.0, 55.0, (40, 3))
    h = 0.3
    delta, d_delta = play_offsets(p, h)
    ref = PlayHysteresis(3, 2 * h)
    q = np.array([ref.update(pi) for pi in p])
    np.testing.assert_allclose(delta, q - p, atol=1e-12)
    # q - p is piecewise linear in h: a small step inside one clipping pattern
    e = 1e-6
    fd = (play_offsets(p, h + e)[0] - play_offsets(p, h - e)[0]) / (2 * e)
    np.testing.assert_allclose(d_delta, fd, atol=1e-6)
    assert set(np.unique(d_delta)) <= {-1.0, 1.0}


def _synthetic(band: float, noise: float, seed: int = 0):
    """A probe-like sequence (random points, every 4th a return to half the last one) of a
    linear 'model' y = A p (6 outputs: position mm, axis in sigma units), measured at the
    play's effective pressures plus noise."""
    rng = np.random.default_rng(seed)
    pts = []
    for k in range(80):
        pts.append(rng.uniform(0.0, 55.0, 3))
        if k % 4 == 3:
            pts.append(0.5 * pts[-1])
    p = np.array(pts)
    A = rng.normal(0.0, 1.0, (6, 3))
    delta, _ = play_offsets(p, 0.5 * band)
    measured = (p + delta) @ A.T + rng.normal(0.0, noise, (len(p), 6))
    rows = np.sort(rng.choice(len(p), 60, replace=False))
    r0 = p[rows] @ A.T - measured[rows]
    return p, r0, np.broadcast_to(A, (len(rows), 6, 3)), rows


@pytest.mark.parametrize("band", [0.5, 1.2])
def test_fit_band_recovers_a_known_band(band):
    p, r0, J, rows = _synthetic(band, noise=0.02)
    fit = fit_band(p, r0, J, rows)
    assert fit.band_kpa == pytest.approx(band, abs=4 * fit.std_kpa)
    assert abs(fit.band_kpa - band) < 0.02 and 0 < fit.std_kpa < 0.01
    assert fit.cost_after < 0.2 * fit.cost_before


def test_fit_band_finds_no_band_where_there_is_none():
    p, r0, J, rows = _synthetic(0.0, noise=0.05, seed=2)
    fit = fit_band(p, r0, J, rows)
    assert fit.band_kpa <= 4 * fit.std_kpa + 1e-12


def test_fit_band_pairs_recovers_the_band_whatever_the_model_error():
    """Pairs (return from above, rise from below in chamber k) of a nonlinear 'robot' seen
    through a model with a large smooth error: the pair differences cancel that error."""
    from softnav.calibrate.hysteresis import fit_band_pairs

    rng = np.random.default_rng(5)
    A = rng.normal(0.0, 1.0, (6, 3))

    def robot(q):
        return A @ q + 0.01 * np.sin(q).sum() * np.ones(6)

    band, h = 0.6, 0.3
    diffs, jks = [], []
    for _ in range(16):
        p = rng.uniform(5.0, 50.0, 3)
        k = int(rng.integers(3))
        q_ret = p + h  # every chamber approached from above
        q_rise = q_ret.copy()
        q_rise[k] = p[k] - h  # chamber k from below
        noise = rng.normal(0.0, 0.01, (2, 6))
        y_ret, y_rise = robot(q_ret) + noise[0], robot(q_rise) + noise[1]
        model_J = 1.05 * A  # the model's sensitivity, 5 % off
        diffs.append(y_rise - y_ret)
        jks.append(model_J[:, k])
    fit = fit_band_pairs(np.array(diffs), np.array(jks))
    assert fit.band_kpa == pytest.approx(band / 1.05, abs=4 * fit.std_kpa + 0.01)
    with pytest.raises(ValueError):
        fit_band_pairs(np.zeros((2, 6)), np.zeros((2, 6)))


def test_probe_pairs_dip_one_chamber_and_return():
    from softnav.config import Probe
    from softnav.control.probe import probe_sequence

    pts, phases = probe_sequence(3, 55.0, Probe(points=8, return_every=2, hysteresis_dip_kpa=3.0))
    assert phases[:6] == ["design", "design", "return", "dip", "rise", "design"]
    for i, ph in enumerate(phases):
        if ph == "rise":
            ret, dip, rise = pts[i - 2], pts[i - 1], pts[i]
            np.testing.assert_array_equal(rise, ret)
            lowered = np.flatnonzero(dip < ret)
            assert len(lowered) == 1 and ret[lowered[0]] - dip[lowered[0]] == pytest.approx(3.0)
    assert len(pts) == 8 + 4 * 3
