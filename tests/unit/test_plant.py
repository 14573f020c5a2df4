"""The simulated robot: FEM-sweep interpolant, P-V relation, hysteresis, tracker noise.

Synthetic sweeps of the constant-curvature stand-in (softnav.plant.synthetic) replace
the FEM, so that the interpolant can be compared with the exact map everywhere.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from softnav.config import Config
from softnav.geometry.frames import paper_grid_pressures, pcc_pose_from_pressure
from softnav.plant import protocol as P
from softnav.plant.fem_plant import FemPlant, plant_config, split_common_mode
from softnav.plant.hysteresis import PlayHysteresis, play
from softnav.plant.params import pump_params, tracker_params
from softnav.plant.pump import PumpDevice, PumpParams
from softnav.plant.rig import make_devices
from softnav.plant.synthetic import pcc_sweep_data, pcc_volume
from softnav.plant.tracker import TrackerDevice, TrackerParams

U_MAX = 55.0


def _pump_params(**kw) -> PumpParams:
    """The config's default pump parameters (softnav.plant.params), with ``kw`` replaced."""
    return replace(pump_params(Config.model_construct()), **kw)


def _tracker_params(**kw) -> TrackerParams:
    """The config's default tracker parameters (softnav.plant.params), with ``kw`` replaced."""
    return replace(tracker_params(Config.model_construct()), **kw)


@pytest.fixture(scope="module")
def plant():
    return FemPlant(pcc_sweep_data(U_MAX, 11).samples)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def _poses(plant, u):
    out = [plant.tip_pose(x) for x in u]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def test_interpolant_exact_at_samples(plant):
    data = pcc_sweep_data(U_MAX, 11).samples
    rows = np.random.default_rng(0).choice(len(data["pressure_kpa"]), 40, replace=False)
    pos, axis = _poses(plant, data["pressure_kpa"][rows])
    assert np.abs(pos - data["tip_position_mm"][rows]).max() < 1e-6
    assert _angle_deg(axis, data["tip_axis"][rows]).max() < 1e-5


def test_interpolant_reproduces_held_out_samples(plant):
    # the 21x21 grid's points between the 11x11 grid's: never seen by the interpolant
    u = paper_grid_pressures(21, U_MAX)
    held_out = np.any(np.abs(np.round(u / 5.5) * 5.5 - u) > 1e-9, axis=1)
    pos, axis = _poses(plant, u[held_out])
    true_pos, true_axis = pcc_pose_from_pressure(u[held_out])
    # 5.5 kPa grid, tip moves ~1.6 mm per kPa: a cubic interpolant holds it to < 0.1 mm, 0.1 deg
    assert np.abs(pos - true_pos).max() < 0.1
    assert _angle_deg(axis, true_axis).max() < 0.1


def test_common_mode_rule_exact_for_constant_curvature(plant):
    # all three chambers inflated: only the arm length changes, which the FEM sensitivities carry
    u = np.random.default_rng(1).uniform(0.0, U_MAX, (50, 3))
    pos, axis = _poses(plant, u)
    true_pos, true_axis = pcc_pose_from_pressure(u)
    assert np.abs(pos - true_pos).max() < 0.1
    assert _angle_deg(axis, true_axis).max() < 0.1
    m, k, a, b = split_common_mode(np.array([10.0, 30.0, 25.0]))
    assert (m, k, a, b) == (10.0, 1, 20.0, 15.0)


def test_sensitivities_missing_means_common_mode_ignored():
    samples = dict(pcc_sweep_data(U_MAX, 7).samples)
    samples["dpos_du"] = np.full_like(samples["dpos_du"], np.nan)
    plant = FemPlant(samples)
    assert not plant.info["common_mode_sensitivities"]
    p1, a1 = plant.tip_pose(np.array([5.0, 20.0, 0.0]))
    p2, a2 = plant.tip_pose(np.array([15.0, 30.0, 10.0]))
    assert np.allclose(p1, p2) and np.allclose(a1, a2)


def test_pressure_volume_inverse_round_trip(plant):
    p = np.random.default_rng(2).uniform(0.0, U_MAX, (100, 3))
    for row in p:
        v = plant.volume_from_pressure(row)
        assert np.allclose(plant.pressure_from_volume(v), row, atol=1e-9)
    # the displaced volume follows the sweep's V(p) between the grid points
    v = np.array([plant.volume_from_pressure(row) for row in p])
    exact = pcc_volume(p) - pcc_volume(np.zeros((1, 3)))
    assert np.abs(v - exact).max() < 0.05  # mm^3, of a ~250 mm^3 swing
    assert np.allclose(plant.volume_from_pressure(np.zeros(3)), 0.0)


def test_pressure_volume_extrapolates_beyond_the_grid(plant):
    v_max = plant.volume_from_pressure(np.full(3, U_MAX))
    p = plant.pressure_from_volume(v_max * 1.2)
    assert np.all(p > U_MAX)  # an over-filled chamber shows an over-pressure (and trips the pump)
    assert np.all(plant.pressure_from_volume(-np.ones(3)) < 0)


def test_non_monotone_pv_refused():
    samples = dict(pcc_sweep_data(U_MAX, 5).samples)
    vol = samples["chamber_volume_mm3"].copy()
    single0 = (samples["pressure_kpa"][:, 1] == 0) & (samples["pressure_kpa"][:, 2] == 0)
    vol[single0 & (samples["pressure_kpa"][:, 0] == U_MAX), 0] = 0.0
    samples["chamber_volume_mm3"] = vol
    with pytest.raises(ValueError, match="not strictly increasing"):
        FemPlant(samples)


def test_play_operator_band():
    band = 2.0
    h = PlayHysteresis(1, band)
    up = np.linspace(0.0, 20.0, 81)
    down = up[::-1]
    q_up = np.array([h.update(np.array([p]))[0] for p in up])
    q_down = np.array([h.update(np.array([p]))[0] for p in down])
    # after the dead band the output trails the input by exactly band / 2, on both branches
    assert np.allclose(q_up[up >= 1.0], up[up >= 1.0] - band / 2)
    assert np.allclose(q_down[down <= 19.0 - band / 2], down[down <= 19.0 - band / 2] + band / 2)
    width = np.interp(10.0, down[::-1], q_down[::-1]) - np.interp(10.0, up, q_up)
    assert width == pytest.approx(band)
    assert np.array_equal(play(np.zeros(2), np.array([0.3, -0.3]), 0.5), np.zeros(2))


def test_tracker_pose_hysteresis_loop(plant):
    band = 1.0
    p_now = np.zeros(3)
    tracker = TrackerDevice(
        plant,
        lambda: p_now,
        _tracker_params(position_noise_mm=0.0, axis_noise_deg=0.0),
        hysteresis=PlayHysteresis(3, band),
    )
    for level in np.linspace(0.0, 30.0, 31):
        p_now[:] = (level, 0.0, 0.0)
        tracker.tick(0.002)
    up = tracker.true_pose()[0].copy()
    for level in np.linspace(30.0, 20.0, 11):
        p_now[:] = (level, 0.0, 0.0)
        tracker.tick(0.002)
    p_now[:] = (20.0, 0.0, 0.0)
    down_at_20 = tracker.true_pose()[0]
    up_at_20 = plant.tip_pose(np.array([20.0 - band / 2, 0.0, 0.0]))[0]
    assert np.allclose(down_at_20, plant.tip_pose(np.array([20.0 + band / 2, 0.0, 0.0]))[0])
    assert np.linalg.norm(down_at_20 - up_at_20) > 0.5  # the loop is visible in the pose
    assert np.allclose(up, plant.tip_pose(np.array([30.0 - band / 2, 0, 0]))[0])


def test_noise_rms_from_config(ci_config, plant):
    _, tracker = make_devices(ci_config, plant, clock=lambda: 0.0)
    n = 3000
    true_pos, true_axis = tracker.true_pose()
    readings = [tracker.measure() for _ in range(n)]
    pos = np.array([r.position_mm for r in readings])
    axis = np.array([r.axis for r in readings])
    rms_pos = float(np.sqrt(np.mean(np.sum((pos - true_pos) ** 2, axis=1))))
    rms_ang = float(np.sqrt(np.mean(_angle_deg(axis, true_axis) ** 2)))
    # RMS of n samples: relative standard error ~ 1 / sqrt(2 n k) (k = 3 or 2 components) < 1 %;
    # 5 % bounds are > 5 standard errors
    assert rms_pos == pytest.approx(ci_config.plant.position_noise_mm, rel=0.05)
    assert rms_ang == pytest.approx(ci_config.plant.axis_noise_deg, rel=0.05)


def test_pump_sensor_noise_statistics(plant):
    pump = PumpDevice(3, U_MAX, plant, _pump_params(sensor_noise_kpa=0.05, seed=3), clock=lambda: 0.0)
    readings = []
    for _ in range(2000):
        pump.tick(0.001)
        readings.append(pump.snapshot().measured_kpa)
    assert np.std(np.array(readings)) == pytest.approx(0.05, rel=0.05)


def test_pump_volumetric_dynamics_reach_setpoint(plant):
    t = [0.0]
    # a slew limit far above the pistons' pace: this test is about the piston speed limit
    params = _pump_params(max_piston_rate_mm3_s=200.0, sensor_noise_kpa=0.0, slew_kpa_s=1e6)
    pump = PumpDevice(3, U_MAX, plant, params, clock=lambda: t[0])
    host = P.HostSession(P.PUMP_ADDRESS)  # the host's half of the session: signs the requests
    host.open(pump.handle(host.hello()).message())
    for msg in (P.Arm(), P.SetPressure(np.array([40.0, 10.0, 0.0]))):
        pump.handle(host.request(msg))
    target_v = plant.volume_from_pressure(np.array([40.0, 10.0, 0.0]))
    dt, steps = 0.002, 0
    while np.any(np.abs(pump.true_pressure() - [40.0, 10.0, 0.0]) > 1e-9):
        t[0] += dt
        pump.tick(dt)
        pump.handle(host.request(P.Heartbeat()))
        steps += 1
        assert steps < 10_000
    # the piston speed limit sets the time: largest volume / rate
    assert steps * dt == pytest.approx(target_v.max() / 200.0, abs=2 * dt)


def test_plant_config_is_the_modified_robot(ci_config):
    cfg = ci_config.model_copy(
        update={"plant": ci_config.plant.model_copy(update={"shear_modulus_scale": 1.2, "points_per_axis": 9})}
    )
    p = plant_config(cfg)
    assert p.robot.material.shear_modulus_mpa == pytest.approx(1.2 * cfg.robot.material.shear_modulus_mpa)
    assert p.sweep.points_per_axis == 9
    assert p.robot.geometry == cfg.robot.geometry and p.controller == cfg.controller
    assert plant_config(ci_config).sweep == ci_config.sweep  # no denser grid unless asked


def test_make_devices_maps_the_config(ci_config, plant):
    pump, tracker = make_devices(ci_config, plant)
    pp = ci_config.plant
    assert pump.params.watchdog_s == pp.watchdog_s
    assert pump.trip_kpa == pytest.approx(pp.trip_factor * ci_config.robot.u_max_kpa)
    assert pump.params.max_piston_rate_mm3_s == pp.max_piston_rate_mm3_s
    assert tracker.params.position_noise_mm == pp.position_noise_mm
    assert tracker._hysteresis.half_band == pytest.approx(pp.hysteresis_kpa / 2)
    assert not pump.armed and np.all(pump.true_pressure() == 0)
    assert math.isfinite(tracker.measure().t_s)
    assert pump.params.slew_kpa_s == pp.slew_kpa_s and pump.params.pv_tolerance_kpa == pp.pv_tolerance_kpa
    assert tracker.params.session_timeout_s == pp.tracker_timeout_s


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("slew_kpa_s", 0.0, "slew_kpa_s"),
        ("slew_kpa_s", float("nan"), "slew_kpa_s"),
        ("pv_tolerance_kpa", -1.0, "pv_tolerance_kpa"),
        ("pv_tolerance_kpa", 0.2, "6 x plant.sensor_noise_kpa"),  # 0.2 <= 6 x 0.05: trips on noise
        ("tracker_timeout_s", 0.0, "tracker_timeout_s"),
        ("tracker_timeout_s", 0.03, "two control periods"),  # ci: 50 Hz, 2 periods = 0.04 s
    ],
)
def test_plant_safety_keys_validated(ci_config, key, value, match):
    from softnav.config import Config

    data = ci_config.model_dump(mode="json")
    data["plant"][key] = value
    with pytest.raises(ValueError, match=match):
        Config.model_validate(data)


def _layered_samples(f, grad, umax: float, levels: int, n: int) -> dict:
    """Samples of an analytic pose map f(u) -> (6,) on the truth sweep's layout: every
    sector (k, k+1) on the common-mode layers of softnav.plant.deviations.common_layers,
    with exact sensitivities (grad(u) -> (6, 3))."""
    from softnav.plant.deviations import common_layers

    cfg = Config.model_validate(
        {
            "name": "t",
            "robot": {
                "geometry": {
                    "outer_radius_mm": 11,
                    "chamber_inner_radius_mm": 2,
                    "chamber_outer_radius_mm": 4,
                    "pitch_radius_mm": 5.5,
                    "length_mm": 60,
                    "tip_cap_mm": 6,
                },
                "material": {"shear_modulus_mpa": 0.038, "bulk_modulus_mpa": 19},
                "u_max_kpa": umax,
            },
            "sweep": {"points_per_axis": n},
        }
    )
    rows = set()
    for layer in common_layers(cfg, levels):
        c, upper, pts = layer.get("common_kpa", 0.0), layer.get("upper_kpa", umax), layer.get("points_per_axis", n)
        for k in range(3):
            for a in np.linspace(0, upper, pts):
                for b in np.linspace(0, upper, pts):
                    u = np.full(3, c)
                    u[k] += a
                    u[(k + 1) % 3] += b
                    rows.add(tuple(np.round(u, 9)))
    u = np.array(sorted(rows))
    out = np.array([f(x) for x in u])
    g = np.array([grad(x) for x in u])
    m = len(u)
    return {
        "pressure_kpa": u,
        "tip_position_mm": out[:, :3],
        "tip_axis": out[:, 3:],
        "dpos_du": g[:, :3],
        "daxis_du": g[:, 3:],
        "chamber_volume_mm3": 100.0 + 2.0 * u,
        "converged": np.ones(m, bool),
    }


def test_common_mode_layers_reach_the_interior():
    """A smooth map with curvature along the common mode (which the first-order rule of one
    layer cannot follow): with plant.common_levels' layers the plant's cubic Hermite in the
    common mode is exact to O(h^4), checked at random interior pressures against the map."""
    umax = 55.0
    A = np.random.default_rng(0).normal(size=(6, 3))

    def f(u):
        s = u / umax
        return np.concatenate([30 * np.sin(A[:3] @ s), np.cos(A[3:] @ s)]) + 5 * s.sum() ** 2

    def grad(u):
        s = u / umax
        g = np.vstack([30 * np.cos(A[:3] @ s)[:, None] * A[:3], -np.sin(A[3:] @ s)[:, None] * A[3:]])
        return (g + 10 * s.sum()) / umax

    one = FemPlant(_layered_samples(f, grad, umax, 2, 9))  # the two-chamber grids only
    layered = FemPlant(_layered_samples(f, grad, umax, 5, 9))
    assert layered.info["common_layers_kpa"] == [0.0, 13.75, 27.5, 41.25]
    rng = np.random.default_rng(1)
    err_one, err_layered, band = [], [], []
    for _ in range(60):
        u = rng.uniform(0, umax, 3)
        want = f(u)
        # the band below the upper faces, where the residual leaves the next layer's grid
        # (max(u) - min(u) above u_max - the next layer): a Taylor step there, not Hermite
        band.append(u.max() > umax - 13.75 * (np.floor(u.min() / 13.75) + 1))
        for plant, errs in ((one, err_one), (layered, err_layered)):
            x, _ = plant.tip_pose(u)
            errs.append(np.linalg.norm(x - want[:3]))
    e1, e5, band = np.array(err_one), np.array(err_layered), np.array(band)
    assert (~band).sum() >= 15 and e1[~band].max() > 1.0  # the first-order rule is mm off inside the cube
    assert e5[~band].max() < 0.02 * e1[~band].max()  # Hermite between layers
    assert np.median(e5[band]) < 0.5 * np.median(e1[band])  # the band: at least better


def _collected_ids() -> set[int]:
    """The ids of every object in the collected generations (not the frozen one)."""
    import gc

    return {id(o) for g in range(3) for o in gc.get_objects(generation=g)}


def test_frozen_heap_freezes_what_was_loaded_and_nests():
    """The real-time runs' heap freeze (softnav.plant.server.frozen_heap): the objects alive at
    entry leave the collected generations (a full collection no longer walks them), the ones
    made inside do not, the inner of two nested freezes changes nothing, and the exit
    unfreezes.

    The frozen count is compared with ``<=``, not ``==``: a frozen object that another thread
    of the process frees (an xdist worker's message thread, a device's tick) leaves the
    permanent generation, so the count can fall by itself; a second freeze would raise it by
    the ``made`` objects, which the generation check sees as well."""
    import gc

    from softnav.plant.server import frozen_heap

    loaded = [[i] for i in range(20000)]  # a loaded model's containers
    assert gc.get_freeze_count() == 0
    with frozen_heap():
        frozen = gc.get_freeze_count()
        assert frozen >= len(loaded)
        collected = _collected_ids()
        assert not any(id(x) in collected for x in loaded)
        made = [[i] for i in range(1000)]
        with frozen_heap():
            assert gc.get_freeze_count() <= frozen
        collected = _collected_ids()
        assert all(id(x) in collected for x in made) and gc.get_freeze_count() <= frozen
    assert gc.get_freeze_count() == 0
    collected = _collected_ids()
    assert all(id(x) in collected for x in loaded)


def test_frozen_heap_leaves_a_callers_freeze_frozen():
    """A heap frozen before frozen_heap (by an embedding application) is not frozen again,
    and the exit does not unfreeze what it did not freeze."""
    import gc

    from softnav.plant.server import frozen_heap

    gc.freeze()
    try:
        before = [[i] for i in range(1000)]  # made after the caller's freeze: collected
        with frozen_heap():
            assert all(id(x) in _collected_ids() for x in before)
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()


def test_frozen_heap_across_threads_unfreezes_at_the_last_exit():
    """Two threads' freezes (a track run and pump-sim's device thread in one process): the
    first entry, exiting first, does not unfreeze under the other; the last exit does."""
    import gc
    import threading

    from softnav.plant.server import frozen_heap

    entered, release, done = threading.Event(), threading.Event(), threading.Event()

    def other():
        with frozen_heap():
            entered.set()
            release.wait(30)
        done.set()

    thread = threading.Thread(target=other)
    try:
        with frozen_heap():  # entered first, exits first
            thread.start()
            assert entered.wait(30)
        assert gc.get_freeze_count() > 0  # the other thread's freeze still holds
    finally:
        release.set()
        if thread.is_alive():
            thread.join(30)
    assert done.is_set() and gc.get_freeze_count() == 0


def test_a_solver_process_that_dies_before_ready_is_a_clean_error():
    """start_solver_process: a child that exits before its first message (here: its target
    raises on the connection it is handed) gives the caller's error naming the process,
    not an EOFError from the pipe."""
    import math

    from softnav.sweep.executors import start_solver_process

    with pytest.raises(ValueError, match="the test solver exited before it was ready"):
        start_solver_process(math.sqrt, (), "softnav-test", "the test solver", 60.0, error=ValueError)
