"""The fabricated robot (softnav.plant.deviations, plant.robot / plant.deviations): each
deviation does what it says, against analytic values computed here."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from softnav.config import ChamberGeometry, Config, RigDeviations, Robot, load_config
from softnav.errors import ConfigError
from softnav.fem.kernels import chamber_volume
from softnav.mesh.build import build_mesh, scaled_jacobian
from softnav.plant import deviations as D
from softnav.plant.pump import PumpDevice, PumpParams
from softnav.plant.robot import LinearPlant
from softnav.plant.tracker import TrackerDevice, TrackerParams

ROOT = Path(__file__).resolve().parents[2]


def _with_chambers(robot: Robot, chambers) -> Robot:
    data = robot.model_dump()
    data["geometry"]["chambers"] = [c.model_dump() for c in chambers]
    return Robot.model_validate(data)


def _rodrigues(rotvec_deg) -> np.ndarray:
    """Rotation matrix of a rotation vector by Rodrigues' formula (independent of scipy)."""
    v = np.radians(np.asarray(rotvec_deg, float))
    th = float(np.linalg.norm(v))
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _polygon_area(r: float, n: int) -> float:
    """Area inside n quadratic (20-node cells') edges through the corners and mid-angle points
    of a circle of radius r: the inscribed n-gon plus n parabolic segments, each 4/3 of its
    chord-sagitta triangle (Archimedes)."""
    a = math.pi / n
    return 0.5 * n * r * r * math.sin(2 * a) + n * (4 / 3) * r * r * math.sin(a) * (1 - math.cos(a))


# ------------------------------------------------------------------ mesh
def test_chamber_radius_moves_the_chamber_volume_by_the_polygon_amount(ci_config):
    robot = ci_config.robot
    g = robot.geometry
    dr = 0.25
    dev = _with_chambers(robot, [ChamberGeometry(), ChamberGeometry(inner_radius_mm=dr), ChamberGeometry()])
    m0, m1 = build_mesh(robot), build_mesh(dev)
    zc = g.length_mm - g.tip_cap_mm
    ns = robot.divisions.chamber_segments
    ri = g.chamber_inner_radius_mm
    v0 = [chamber_volume(m0.points[f]) for f in m0.pressure_faces]
    v1 = [chamber_volume(m1.points[f]) for f in m1.pressure_faces]
    # the chamber's wall: ns parabolic arcs through its inner circle, extruded to the cap
    assert v0[1] == pytest.approx(_polygon_area(ri, ns) * zc, rel=1e-12)
    assert v1[1] - v0[1] == pytest.approx((_polygon_area(ri + dr, ns) - _polygon_area(ri, ns)) * zc, rel=1e-10)
    assert v1[0] == pytest.approx(v0[0], rel=1e-12) and v1[2] == pytest.approx(v0[2], rel=1e-12)
    assert scaled_jacobian(m1.points, m1.hexes).min() > 0.3


def _rotation_mismatch(points: np.ndarray, n: int) -> float:
    """Largest distance from a node rotated by 360/n deg about z to the nearest node."""
    from scipy.spatial import cKDTree

    c, s = math.cos(2 * math.pi / n), math.sin(2 * math.pi / n)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    d, _ = cKDTree(points).query(points @ R.T)
    return float(d.max())


def test_zero_deviation_mesh_is_n_fold_symmetric_and_a_deviated_one_is_not(ci_config):
    robot = ci_config.robot
    n = robot.geometry.n_chambers
    zero = _with_chambers(robot, [ChamberGeometry()] * n)
    m_nom, m_zero = build_mesh(robot), build_mesh(zero)
    assert np.array_equal(m_nom.hexes, m_zero.hexes)
    assert np.abs(m_nom.points - m_zero.points).max() < 1e-12
    assert _rotation_mismatch(m_zero.points, n) < 1e-9
    shifted = _with_chambers(
        robot, [ChamberGeometry(), ChamberGeometry(radial_mm=0.2, angle_deg=1.0), ChamberGeometry(wall_mm=0.15)]
    )
    m = build_mesh(shifted)
    assert _rotation_mismatch(m.points, n) > 0.1
    # chamber 1's centre moved by (0.2 mm radially, 1 deg): its inner-circle nodes' mean
    rp = robot.geometry.pitch_radius_mm + 0.2
    want = rp * np.array([math.cos(2 * math.pi / 3 + math.radians(1.0)), math.sin(2 * math.pi / 3 + math.radians(1.0))])
    base = m.points[np.unique(m.pressure_faces[1][:, [0, 3]])]
    ring = base[np.abs(base[:, 2]) < 1e-12, :2]
    assert np.allclose(ring.mean(axis=0), want, atol=1e-9)


def test_wrap_pitch_deviation_scales_the_chamber_wrap_density(ci_config):
    robot = ci_config.robot
    p = robot.wrapping.wrap_pitch_mm
    m0 = build_mesh(robot)
    m1 = build_mesh(_with_chambers(robot, [ChamberGeometry(wrap_pitch_mm=0.25), ChamberGeometry(), ChamberGeometry()]))
    a0 = m0.wrap_density_mm[m0.wrap_chamber == 0].sum()
    a1 = m1.wrap_density_mm[m1.wrap_chamber == 0].sum()
    assert a1 / a0 == pytest.approx(p / (p + 0.25), rel=1e-12)  # windings per length ~ 1 / pitch
    assert m1.wrap_density_mm[m1.wrap_chamber == 1].sum() == pytest.approx(a0, rel=1e-12)


# ------------------------------------------------------------------ the rig
def test_registration_and_coil_offset_are_applied_exactly():
    rot, trans, coil = (0.3, -0.7, 1.1), np.array([4.0, -2.0, 0.5]), 2.5
    dev = RigDeviations(registration_rotation_deg=rot, registration_translation_mm=tuple(trans), coil_offset_mm=coil)
    plant = LinearPlant()
    tracker = TrackerDevice(
        plant,
        lambda: np.array([10.0, 3.0, 0.0]),
        TrackerParams(0.0, 0.0, 1.0, 0),
        clock=lambda: 0.0,
        sensor_frame=D.sensor_frame(dev),
    )
    x, a = plant.tip_pose(np.array([10.0, 3.0, 0.0]))
    pose = tracker.measure()
    R = _rodrigues(rot)
    assert np.allclose(pose.position_mm, R @ (x + coil * a) + trans, atol=1e-12)
    assert np.allclose(pose.axis, R @ a, atol=1e-12)
    tx, ta = tracker.true_pose()  # the truth is never transformed
    assert np.allclose(tx, x) and np.allclose(ta, a)


def test_mount_rotates_and_shifts_the_tip_and_tilts_gravity(ci_config):
    tilt, off = (1.0, -2.0, 0.5), (0.4, 0.1, -0.3)
    dev = RigDeviations(mount_tilt_deg=tilt, mount_offset_mm=off, trapped_air_mm3=0, tubing_compliance_mm3_per_kpa=0)
    body = LinearPlant()
    rig = D.RigPlant(body, dev)
    u = np.array([5.0, 20.0, 1.0])
    x, a = body.tip_pose(u)
    y, b = rig.tip_pose(u)
    R = _rodrigues(tilt)
    assert np.allclose(y, R @ x + np.array(off), atol=1e-12) and np.allclose(b, R @ a, atol=1e-12)
    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"deviations": dev})})
    g = np.array(D.truth_config(cfg).solver.gravity_direction)
    assert np.allclose(g, R.T @ np.array(ci_config.solver.gravity_direction), atol=1e-12)


def test_line_compliance_softens_the_pv_relation_by_the_analytic_amount():
    C, V0, patm = 0.3, 12.0, 101.325
    dev = RigDeviations(tubing_compliance_mm3_per_kpa=C, trapped_air_mm3=V0, atmosphere_kpa=patm)
    body = LinearPlant(compliance_mm3_per_kpa=2.0)
    rig = D.RigPlant(body, dev)
    p = np.array([0.0, 17.0, 55.0])
    extra = rig.volume_from_pressure(p) - body.volume_from_pressure(p)
    # Boyle: V0 p_atm = V (p_atm + p), so the bubble gives up V0 - V = V0 p / (p_atm + p)
    assert np.allclose(extra, C * p + V0 * p / (patm + p), rtol=1e-13, atol=1e-13)
    # small-signal compliance at rest: chamber + tubing + V0 / p_atm
    h = 1e-5
    slope = (rig.volume_from_pressure(np.full(3, h)) - rig.volume_from_pressure(np.full(3, -h))) / (2 * h)
    assert np.allclose(slope, 2.0 + C + V0 / patm, rtol=1e-8)
    v = rig.volume_from_pressure(p)
    assert np.allclose(rig.pressure_from_volume(v), p, atol=1e-6)


def _pump(gain, offset, plant, tolerance=1.6):
    params = PumpParams(
        watchdog_s=10.0,
        trip_factor=1.5,
        max_piston_rate_mm3_s=1e4,
        sensor_noise_kpa=0.0,
        slew_kpa_s=1e4,
        pv_tolerance_kpa=5.0,
        seed=0,
        sensor_gain=tuple(gain),
        sensor_offset_kpa=tuple(offset),
        sensor_tolerance_kpa=tolerance,
    )
    return PumpDevice(3, 55.0, plant, params, clock=lambda: 0.0)


def test_sensor_gain_and_offset():
    from softnav.plant import protocol as P

    gain, offset = np.array([1.02, 0.985, 1.0]), np.array([0.4, -0.6, 0.0])
    pump = _pump(gain, offset, LinearPlant())
    # at rest (vented, true 0 kPa) the sensors read their offsets
    assert np.allclose(pump.snapshot().measured_kpa, offset, atol=1e-12)
    pump._armed = True  # the handlers' session logic is tested elsewhere; here the physics
    setpoint = np.array([30.0, 12.0, 50.0])
    pump._on_set_pressure(P.SetPressure(setpoint))
    for _ in range(50):
        pump.tick(0.01)
    # the firmware holds what its sensor reads as the setpoint: true = (set - offset) / gain
    assert np.allclose(pump.true_pressure(), (setpoint - offset) / gain, atol=1e-9)
    assert np.allclose(pump.snapshot().measured_kpa, setpoint, atol=1e-9)
    assert pump.fault == P.FaultCode.NONE


def _at_u_max(pump):
    from softnav.plant import protocol as P

    pump._armed = True
    assert isinstance(pump._on_set_pressure(P.SetPressure(np.full(3, 55.0))), P.Ack)  # u_max: accepted
    for _ in range(100):
        pump.tick(0.01)
    return pump.true_pressure()


def test_the_true_pressure_stays_below_u_max_on_the_fabricated_rig():
    from softnav.config import pressure_ceiling_kpa
    from softnav.plant.params import pump_params

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    params = pump_params(cfg)
    gain, offset = D.sensor_calibration(cfg.plant.deviations, 3)
    # the drawn sensors, closed form: reading = g p + o; chamber 1 reads 55 at 56.1 kPa true
    assert (55.0 - offset[1]) / gain[1] == pytest.approx(56.11, abs=0.01)
    ceiling = pressure_ceiling_kpa(cfg)
    assert ceiling == cfg.robot.u_max_kpa - cfg.plant.sensor_tolerance_kpa == 53.5
    true = _at_u_max(PumpDevice(3, 55.0, LinearPlant(), replace(params, sensor_noise_kpa=0.0), clock=lambda: 0.0))
    assert np.allclose(true, (ceiling - offset) / gain, atol=1e-9)  # held at the ceiling's reading
    assert np.all(true <= cfg.robot.u_max_kpa) and true.max() == pytest.approx(54.59, abs=0.01)


def test_the_host_clamps_to_the_same_ceiling(ci_config):
    from softnav.config import pressure_ceiling_kpa
    from softnav.control.safety import safe_command

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    sent = safe_command(np.array([55.0, 54.0, 10.0]), pressure_ceiling_kpa(cfg), np.zeros(3))
    assert np.allclose(sent, [53.5, 53.5, 10.0])
    assert pressure_ceiling_kpa(ci_config) == ci_config.robot.u_max_kpa  # an ideal sensor: no margin


def test_a_sensor_outside_its_stated_tolerance_is_refused():
    gain, offset = np.array([1.02, 0.985, 1.0]), np.array([0.4, -0.6, 0.0])  # up to 1.5 kPa off
    with pytest.raises(ValueError, match=r"above their stated tolerance sensor_tolerance_kpa = 1\.4"):
        _pump(gain, offset, LinearPlant(), tolerance=1.4)


def test_sensor_calibration_is_seeded_and_has_the_configured_spread():
    dev = RigDeviations(seed=3, sensor_gain_sd=0.02, sensor_offset_sd_kpa=0.5)
    g1, o1 = D.sensor_calibration(dev, 4000)
    g2, o2 = D.sensor_calibration(dev, 4000)
    assert np.array_equal(g1, g2) and np.array_equal(o1, o2)
    assert np.std(g1 - 1) == pytest.approx(0.02, rel=0.05) and np.std(o1) == pytest.approx(0.5, rel=0.05)


def test_fabrication_draws_are_seeded_and_absolute(ci_config):
    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    r1, r2 = D.truth_robot(cfg), D.truth_robot(cfg)
    assert r1.geometry.chambers == r2.geometry.chambers
    assert any(abs(c.inner_radius_mm) > 1e-3 for c in r1.geometry.chambers)
    # the simulated robot does not move when the model (robot:) is recalibrated
    softer = ci_config.robot.model_copy(update={"material": ci_config.robot.material.with_shear_scale(0.7)})
    recal = cfg.model_copy(update={"robot": softer})
    assert D.truth_robot(recal) == r1
    assert D.truth_config(recal).robot == D.truth_config(cfg).robot
    reseeded = cfg.plant.deviations.model_copy(update={"seed": 9})
    other = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"deviations": reseeded})})
    assert D.truth_robot(other).geometry.chambers != r1.geometry.chambers


# ------------------------------------------------------------------ validation
def _data():
    import yaml

    return yaml.safe_load((ROOT / "configs" / "ci_fabricated.yaml").read_text())


def _load(tmp_path, data):
    import yaml

    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return load_config(p)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d["plant"].update(shear_modulus_scale=1.2), "plant.shear_modulus_scale = 1.2"),
        (lambda d: d["plant"].pop("robot"), "plant.deviations: "),
        (lambda d: d["plant"]["robot"].update(u_max_kpa=40.0), "plant.robot.u_max_kpa = 40.0: below"),
        (lambda d: d["plant"]["deviations"].update(sensor_gain_sd=-0.1), "plant.deviations.sensor_gain_sd"),
        (lambda d: d["plant"]["deviations"].update(mount_tilt_deg=[0, 0]), "plant.deviations.mount_tilt_deg"),
        (lambda d: d["plant"]["robot"]["geometry"].update(chambers=[{}, {}]), "geometry.chambers: 2 entries"),
        (
            lambda d: d["plant"]["robot"]["geometry"].update(chambers=[{}, {"angle_deg": 30.0}, {}]),
            "geometry.chambers.1.angle_deg",
        ),
        (
            lambda d: d["plant"]["robot"]["geometry"].update(chambers=[{"wall_mm": -1.8}, {}, {}]),
            "geometry.chambers.0.wall_mm",
        ),
        (lambda d: d["probe"].update(points=1), "probe.points = 1"),
        (lambda d: d["probe"].update(hold_max_s=0.5), "probe.hold_max_s = 0.5"),
    ],
)
def test_bad_values_are_one_line_errors_naming_the_key(tmp_path, edit, words):
    data = _data()
    data.setdefault("probe", {})
    edit(data)
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, data)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_unset_new_keys_keep_the_section_hashes(ci_config):
    from softnav.hashing import content_hash

    dumped = ci_config.model_dump()
    assert "robot" not in dumped["plant"] and "deviations" not in dumped["plant"]
    assert "chambers" not in dumped["robot"]["geometry"]
    assert content_hash(ci_config.plant) == content_hash(Config.model_validate(dumped).plant)


def test_a_recalibrated_model_keeps_the_truth_and_probe_keys():
    """calibrated.yaml rewrites robot:, so the truth sweep and the probe must not depend on it."""
    from softnav.stages import PROBE, TRUTH

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    robot = cfg.robot.model_copy(update={"material": cfg.robot.material.with_shear_scale(1.3)})
    recal = cfg.model_copy(update={"robot": robot})
    assert TRUTH.key_sections(recal) == TRUTH.key_sections(cfg)
    assert PROBE.key_sections(recal) == PROBE.key_sections(cfg)
    # ... while the old plant (a factor on the model) moves with it
    old = load_config(ROOT / "configs" / "ci.yaml")
    old_recal = old.model_copy(update={"robot": old.robot.model_copy(update={"material": robot.material})})
    assert TRUTH.key_sections(old_recal) != TRUTH.key_sections(old)


def test_a_model_on_graded_levels_gets_a_uniform_truth_grid_with_its_layers():
    """configs/paper_fabricated.yaml: the model's sweep solves graded levels_kpa, the truth
    plant.points_per_axis uniform levels with plant.common_levels layers. The truth config
    used to keep the model's levels_kpa, so its layers refused it (the paper pipeline's truth
    stage stopped on a ConfigError)."""
    from softnav.sweep.grid import grid_levels

    cfg = load_config(ROOT / "configs" / "paper_fabricated.yaml")
    assert cfg.sweep.levels_kpa is not None and cfg.plant.common_levels is not None
    truth = D.truth_config(cfg)
    n, umax = cfg.plant.points_per_axis, cfg.robot.u_max_kpa
    np.testing.assert_array_equal(grid_levels(truth), np.linspace(0.0, umax, n))
    parts = D.sector_configs(truth, cfg.plant.common_levels)
    assert len(parts) == 3 * (cfg.plant.common_levels - 1)  # every sector on every layer but the top point
    top = parts[-1].sweep  # the last layer: c = u_max (L - 2) / (L - 1), its extent what is left
    assert top.common_kpa == pytest.approx(umax * (cfg.plant.common_levels - 2) / (cfg.plant.common_levels - 1))
    assert top.common_kpa + top.upper_kpa == pytest.approx(umax)


@pytest.mark.slow
def test_fem_truth_of_the_fabricated_robot_solves_every_sector(tmp_path):
    """The real FEM truth sweep on a 3 x 3 grid per sector (27 solves, ~20-40 s)."""
    from softnav.io import schema
    from softnav.plant.fem_plant import FemPlant
    from softnav.stages import TRUTH
    from softnav.stages.base import RunContext

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    # the two-chamber grids only (the common-mode layers: tests/unit/test_plant.py)
    cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"points_per_axis": 3, "common_levels": None})})
    out = tmp_path / "truth_sweep.h5"
    summary = TRUTH.run(cfg, {}, out, RunContext(workers=2))
    assert summary.n_points == 27 and summary.n_failed == 0 and summary.n_derived == 0
    assert not list(tmp_path.glob(".truth_sweep.sector*"))  # parts removed after the merge
    data = schema.read_sweep(out)
    assert not data.samples["derived"].any() and data.attrs["sectors_solved"] == 3
    assert len(data.samples["pressure_kpa"]) == 27 - 3 - 5  # shared axes and rest point once
    plant = FemPlant(data.samples)
    assert plant.info["samples_per_sector"] == [9, 9, 9]
    # the held-out points shared out between the sectors (4 each), the merged table's error there
    P = data.holdout["pressure_kpa"]
    assert len(P) == 12 and data.attrs["holdout_converged"] == 12
    assert [int(np.sum((P[:, k] > 0) & (P[:, (k + 1) % 3] > 0))) for k in range(3)] == [4, 4, 4]
    assert data.attrs["holdout_position_max_mm"] == pytest.approx(data.holdout["table_position_error_mm"].max())
    # not 3-fold symmetric: chamber k's response rotated back onto chamber 0's differs
    u = 27.5
    x0, _ = plant.tip_pose(np.array([u, 0.0, 0.0]))
    v0 = plant.volume_from_pressure(np.array([u, 0.0, 0.0]))[0]
    for k in (1, 2):
        e = np.zeros(3)
        e[k] = u
        xk, _ = plant.tip_pose(e)
        c, s = math.cos(-2 * math.pi * k / 3), math.sin(-2 * math.pi * k / 3)
        back = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ xk
        assert np.linalg.norm(back - x0) > 0.1
        assert abs(plant.volume_from_pressure(e)[k] / v0 - 1) > 0.01


def test_a_default_probe_section_stays_out_of_dumps(ci_config):
    """The report's key is the whole config: a config without probe: keeps its hash."""
    assert "probe" not in ci_config.model_dump()
    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    changed = cfg.model_copy(update={"probe": cfg.probe.model_copy(update={"points": 32})})
    assert changed.model_dump()["probe"]["points"] == 32


def test_fabricated_configs_round_trip_through_their_dumps():
    """Stages rebuild configs from dumps (sweep tasks, pipelines): the dump must validate."""
    for name in ("ci_fabricated", "paper_fabricated"):
        cfg = load_config(ROOT / "configs" / f"{name}.yaml")
        assert Config.model_validate(cfg.model_dump()) == cfg
        assert Config.model_validate_json(cfg.model_dump_json()) == cfg


def test_sector_sweeps_merge_into_one_plant(tmp_path):
    """Three sector sweeps (here cut from a synthetic sweep) merge with the shared axes once,
    and the plant built on the merge interpolates every sector from its own rows."""
    from softnav.io import schema
    from softnav.plant.fem_plant import FemPlant
    from softnav.plant.synthetic import pcc_sweep_data
    from softnav.sweep.sectors import merge_sweeps

    full = pcc_sweep_data(55.0, 5)
    u = full.samples["pressure_kpa"]
    parts = []
    for k in range(3):
        rows = np.abs(u[:, (k + 2) % 3]) < 1e-12  # sector (k, k+1): the third chamber at 0
        samples = {name: v[rows] for name, v in full.samples.items()}
        samples["derived"] = np.zeros(rows.sum(), bool)
        parts.append(tmp_path / f"s{k}.h5")
        schema.write_sweep(parts[-1], schema.SweepData(samples=samples, attrs=dict(full.attrs)))
    out = tmp_path / "merged.h5"
    n = merge_sweeps(parts, out, "abc")
    assert n == 3 * 16 + 3 * 4 + 1  # 4 x 4 interiors, 3 axes of 4 shared by two grids, the rest point
    merged = schema.read_sweep(out)
    assert merged.attrs["config_sha256"] == "abc" and merged.attrs["sectors_solved"] == 3
    assert len({tuple(p) for p in merged.samples["pressure_kpa"]}) == n
    a, b = FemPlant(merged.samples), FemPlant(full.samples)
    assert a.info["samples_per_sector"] == [25, 25, 25]
    for p in ([30.0, 5.0, 0.0], [0.0, 40.0, 12.0], [7.0, 0.0, 50.0], [10.0, 20.0, 30.0]):
        assert np.allclose(a.tip_pose(np.array(p))[0], b.tip_pose(np.array(p))[0], atol=1e-9)


def test_the_models_common_mode_layers_are_the_truths_and_leave_its_key():
    """sweep.common_levels (the controller's model, configs/ci_fabricated.yaml) solves the
    truth's layers: one sector per layer for a symmetric model (the copies fill the others),
    every sector for one that is not; each part a plain grid; the truth sweep's key, which
    hashes the sweep section of its own config, does not move with the model's layers."""
    from softnav.stages import TRUTH

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    assert cfg.sweep.common_levels == 5 and cfg.sweep.symmetry_copies
    without = cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"common_levels": None})})
    assert TRUTH.key_sections(cfg) == TRUTH.key_sections(without)
    parts = D.sector_configs(cfg, cfg.sweep.common_levels)
    assert [p.sweep.common_kpa for p in parts] == [0.0, 13.75, 27.5, 41.25]
    assert all(p.sweep.chambers == (0, 1) and p.sweep.common_levels is None for p in parts)
    assert [p.sweep.points_per_axis for p in parts] == [5, 4, 3, 3]
    unequal = cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"symmetry_copies": False})})
    assert len(D.sector_configs(unequal, 5)) == 12
    data = cfg.model_dump()
    data["sweep"]["levels_kpa"] = [0.0, 20.0, 55.0]
    with pytest.raises(ValueError, match="common_levels"):
        Config.model_validate(data)
