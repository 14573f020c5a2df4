"""The tip-force Kalman filter (softnav.control.load_estimate) on a cantilever whose
compliance is the closed form: a straight robot of length L = 60 mm, bending stiffness EI,
tip force f: dx = L^3 / (3 EI) f_lat, dn = L^2 / (2 EI) f_lat (Euler-Bernoulli), axial
dx = L / (EA) f_ax. Readings: the true loaded pose plus the tracker's noise (0.5 mm,
0.3 deg per component). Checked: the estimate's error against the filter's own
covariance (NEES), its settling after a step, the axial component held at the prior, and
the contact test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from softnav.control.load_estimate import (
    FORCE_RATE_N_SQRT_S,
    LoadedModelPose,
    LoadEstimator,
    contact_detected,
)
from softnav.lookup.table import SampleTable

L, EI, EA = 60.0, 1300.0, 40.0  # mm, N mm^2, N (the ci robot's order)
SIG_X, SIG_N = 0.5, math.radians(0.3)
DT = 0.02


def cantilever_table() -> SampleTable:
    u = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]])
    m = len(u)
    C = np.diag([L**3 / (3 * EI), L**3 / (3 * EI), L / EA])
    D = np.zeros((3, 3))
    D[0, 0] = D[1, 1] = L**2 / (2 * EI)
    pos = np.tile([0.0, 0.0, L], (m, 1))
    axis = np.tile([0.0, 0.0, 1.0], (m, 1))
    return SampleTable(
        u,
        pos,
        axis,
        pos + axis * 100.0,
        np.ones(m, bool),
        dpos_df=np.broadcast_to(C, (m, 3, 3)).copy(),
        daxis_df=np.broadcast_to(D, (m, 3, 3)).copy(),
    )


def free_model(u):
    return np.array([0.0, 0.0, L]), np.array([0.0, 0.0, 1.0])


def run(force_at, steps, seed=0):
    table = cantilever_table()
    est = LoadEstimator(free_model, table, SIG_X, SIG_N)
    C, D = table.dpos_df[0], table.daxis_df[0]
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        f = force_at(k * DT)
        x = np.array([0.0, 0.0, L]) + C @ f + SIG_X * rng.standard_normal(3)
        n = np.array([0.0, 0.0, 1.0]) + D @ f + SIG_N * rng.standard_normal(3)
        out.append((f, est.step(np.zeros(3), x, n, DT)))
    return out


def test_estimate_errors_match_the_filters_covariance():
    """NEES of the lateral components over 1000 readings of a force that walks as the
    filter assumes (q = FORCE_RATE_N_SQRT_S across the axis): the mean of e^T P^-1 e over
    the 2 lateral dofs is 2 for a consistent filter (chi-square, 2 dof). (A constant force
    gives 1.3-1.4: the walk the filter allows for does not happen.)"""
    rng = np.random.default_rng(7)
    walk = np.cumsum(FORCE_RATE_N_SQRT_S * math.sqrt(DT) * rng.standard_normal((1000, 3)), axis=0)
    walk[:, 2] = 0.0
    res = run(lambda t: walk[round(t / DT)], 1000)[200:]
    e = np.array([r.force_n[:2] - f[:2] for f, r in res])
    P = np.array([r.covariance_n2[:2, :2] for _, r in res])
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)
    # consecutive estimates are correlated: the mean of 800 is good to ~+-25 %
    assert 1.5 < nees.mean() < 2.5, nees.mean()
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.005


def test_a_step_load_is_followed_within_a_second_and_the_axis_holds():
    res = run(lambda t: np.array([0.0, 0.02, 0.0]) if t >= 1.0 else np.zeros(3), 150)
    before = np.array([r.force_n for f, r in res[25:50]])
    after = np.array([r.force_n for f, r in res[100:]])  # from 1 s after the step
    assert np.sqrt(np.mean(np.sum(before**2, axis=1))) < 0.004
    assert np.sqrt(np.mean(np.sum((after - [0.0, 0.02, 0.0]) ** 2, axis=1))) < 0.004
    # the axial component is not estimated: zero, with zero variance
    P = res[-1][1].covariance_n2
    assert np.all(after[:, 2] == 0.0) and P[2, 2] == 0.0
    # across the axis the walk and the readings balance: the scalar steady state
    # P = (-Q + sqrt(Q^2 + 4 Q R_f)) / 2 (after an update), Q = q^2 dt, R_f a reading's
    # variance in force (position and axis combined)
    r_f = 1.0 / ((L**3 / (3 * EI) / SIG_X) ** 2 + (L**2 / (2 * EI) / SIG_N) ** 2)
    q = FORCE_RATE_N_SQRT_S**2 * DT
    assert P[0, 0] == pytest.approx((-q + math.sqrt(q * q + 4 * q * r_f)) / 2, rel=0.02)


def test_the_loaded_forward_map_moves_the_model_by_the_estimate():
    table = cantilever_table()
    est = LoadEstimator(free_model, table, SIG_X, SIG_N)
    est.f = np.array([0.01, 0.0, 0.0])
    x, n = LoadedModelPose(free_model, est)(np.zeros(3))
    assert x[0] == pytest.approx(L**3 / (3 * EI) * 0.01)
    assert n[0] / n[2] == pytest.approx(L**2 / (2 * EI) * 0.01)


def test_contact_is_a_significant_push_along_the_wall_normal():
    res = run(lambda t: np.array([0.0, 0.02, 0.0]), 150)[-1][1]
    assert contact_detected(res, [0.0, 1.0, 0.0])
    assert not contact_detected(res, [0.0, -1.0, 0.0])  # pulled away from the wall: no contact
    assert not contact_detected(res, [1.0, 0.0, 0.0])  # across the normal
    weak = run(lambda t: np.array([0.0, 0.001, 0.0]), 150)[-1][1]
    assert not contact_detected(weak, [0.0, 1.0, 0.0])  # 1 mN: within the noise


def test_a_table_without_compliance_is_refused():
    t = cantilever_table()
    bare = SampleTable(t.pressure_kpa, t.tip_position_mm, t.tip_axis, t.target_point_mm, t.hit)
    with pytest.raises(ValueError, match="dpos_df"):
        LoadEstimator(free_model, bare, SIG_X, SIG_N)


# ---- the force limit in the QP


def _kkt_with_active_row(J, a, b, dy, lam, w):
    """The optimum of min 1/2 lam |du|^2 + w 1.du, J du = dy, a.du = b (the row active,
    no box): one linear KKT system, solved apart from the IK's code."""
    m, n = J.shape
    G = np.vstack([J, a[None]])
    K = np.block([[lam * np.eye(n), G.T], [G, np.zeros((m + 1, m + 1))]])
    sol = np.linalg.solve(K, np.concatenate([np.full(n, -w), dy, [b]]))
    return sol[:n], sol[-1]  # du, the row's multiplier


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_active_force_limit_holds_the_predicted_push_at_its_bound(seed):
    from softnav.control.ik import IKParams, solve_ik
    from softnav.control.load_estimate import WallLimit, wall_force_row

    rng = np.random.default_rng(seed)
    J, dy = rng.standard_normal((2, 3)), 0.3 * rng.standard_normal(2)
    dpos, C = rng.standard_normal((3, 3)), np.diag([50.0, 50.0, 1.0])  # mm/kPa, mm/N
    u, params = np.full(3, 25.0), IKParams(u_max_kpa=55.0, lam=1.0, w=0.1)
    free = solve_ik(J, u, dy, params)
    nu = rng.standard_normal(3)
    nu /= np.linalg.norm(nu)
    a, _ = wall_force_row(dpos, C, WallLimit(nu, 0.0, 1.0))
    if a @ free.du < 0:  # a step that pushes the wall
        nu = -nu
        a = -a
    push = float(a @ free.du)
    wall = WallLimit(nu, force_n=0.3, limit_n=0.3 + 0.5 * push)  # half the free step's push allowed
    row = wall_force_row(dpos, C, wall)
    assert np.allclose(row[0], -(dpos.T @ nu) / (nu @ C @ nu)) and row[1] == pytest.approx(0.5 * push)
    held = solve_ik(J, u, dy, params, inequality=row)
    ref, mult = _kkt_with_active_row(J, row[0], row[1], dy, params.lam, params.w)
    assert mult > 0  # the row binds
    assert np.allclose(held.du, ref, atol=1e-6)
    assert wall.force_n + row[0] @ held.du == pytest.approx(wall.limit_n, abs=1e-6)  # the push at the limit
    assert held.status == "optimal" and np.linalg.norm(J @ held.du - dy) < 1e-6
    # a limit the free step keeps: the same step as without it
    loose = solve_ik(J, u, dy, params, inequality=(row[0], 2.0 * push))
    assert np.allclose(loose.du, free.du, atol=1e-9)


def test_a_push_already_above_the_limit_backs_off_as_far_as_the_box_allows():
    from softnav.control.ik import IKParams, solve_ik

    J, dy = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), np.array([0.0, 0.0])
    params = IKParams(u_max_kpa=55.0, du_max_kpa=2.0)
    a = np.array([0.0, 0.0, 0.01])  # N/kPa: chamber 3 alone pushes the wall
    res = solve_ik(J, np.full(3, 10.0), dy, params, inequality=(a, -1.0))  # 1 N over: out of reach
    assert res.du[2] == pytest.approx(-2.0, abs=1e-6)  # the whole trust region away from the wall


def test_the_body_pressure_is_the_play_bands_output_so_hysteresis_is_not_read_as_a_force():
    """A body that bends with the play operator's output (the simulated robot's
    softnav.plant.hysteresis.PlayHysteresis, 0.5 kPa band) at 0.1 mm/kPa along x, no load,
    exact readings, the pressure swept up and down: the estimator reading the model at the
    measured pressures sees the band's lag (0.025 mm along x, the axis unmoved) as a force,
    near the weighted least-squares force of that reading; with the band it reads none."""
    from softnav.plant.hysteresis import PlayHysteresis

    table = cantilever_table()
    C, D = table.dpos_df[0], table.daxis_df[0]
    g = np.array([0.1, 0.0, 0.0])  # mm/kPa, chamber 1 bends along x

    def model(u):
        return np.array([0.0, 0.0, L]) + g * u[0], np.array([0.0, 0.0, 1.0])

    peak = {}
    for band in (0.0, 0.5):
        body = PlayHysteresis(3, 0.5)
        est = LoadEstimator(model, table, SIG_X, SIG_N, band_kpa=band)
        forces = []
        for k in range(400):
            u = np.array([10.0 + 8.0 * math.sin(2 * math.pi * k / 100), 0.0, 0.0])
            x, n = model(body.update(u))
            forces.append(est.step(u, x, n, DT).force_n)
        peak[band] = float(np.max(np.abs(np.array(forces)[200:, 0])))
    H = np.vstack([C, D])[:, :2]
    W = np.diag([SIG_X**-2] * 3 + [SIG_N**-2] * 3)
    lag = np.concatenate([g * 0.25, np.zeros(3)])
    f_ls = np.linalg.solve(H.T @ W @ H, H.T @ W @ lag)[0]  # ~0.07 mN: the axis holds it down
    assert peak[0.0] > 0.5 * abs(f_ls), (peak, f_ls)
    assert peak[0.5] < 1e-9, peak
