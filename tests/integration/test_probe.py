"""`softnav probe` on the fake clock: the real firmware and clients over a DirectLink
against the fabricated rig (configs/ci_fabricated.yaml's deviations) on a
constant-curvature body (no FEM), checked against values computed here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from softnav.config import Config, Probe, load_config
from softnav.control.probe import ProbeRun, probe_design, probe_sequence
from softnav.io import schema
from softnav.plant import deviations as D
from softnav.plant.fem_plant import FemPlant
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import PROBE
from softnav.stages.base import RunContext
from softnav.stages.probe import ProbeAborted

ROOT = Path(__file__).resolve().parents[2]
U_MAX = 55.0


def _cfg(tmp_path, **probe) -> tuple[Config, Path]:
    data = yaml.safe_load((ROOT / "configs" / "ci_fabricated.yaml").read_text())
    data["probe"] = {"realtime": False, "points": 8, "return_every": 2, **probe}
    path = tmp_path / "probe.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_config(path), path


@pytest.fixture(scope="module")
def truth(tmp_path_factory):
    path = tmp_path_factory.mktemp("probe") / "truth.h5"
    schema.write_sweep(path, pcc_sweep_data(U_MAX, 11))
    return path


# ------------------------------------------------------------------ the design
def test_sobol_design_stratifies_every_axis():
    n = 16
    p = Probe(points=n, seed=4)
    x = probe_design(3, U_MAX, p)
    assert x.shape == (n, 3) and x.min() >= 0 and x.max() <= U_MAX
    # exactly one point in each of the n equal bins of every axis
    for k in range(3):
        bins = np.floor(x[:, k] / U_MAX * n).astype(int)
        assert sorted(bins) == list(range(n)), k
    assert np.array_equal(x, probe_design(3, U_MAX, p))  # seeded
    assert probe_design(3, U_MAX, Probe(points=10)).shape == (16, 3)  # Sobol: a power of two


def test_returns_step_back_towards_zero():
    p = Probe(points=8, return_every=2, return_fraction=0.4, hysteresis_dip_kpa=0.0)
    x, phases = probe_sequence(3, U_MAX, p)
    assert phases == ["design", "design", "return"] * 4
    for i in range(2, len(x), 3):
        assert np.allclose(x[i], 0.4 * x[i - 1], rtol=1e-15)


# ------------------------------------------------------------------ a run
@pytest.fixture(scope="module")
def run_output(tmp_path_factory, truth):
    tmp = tmp_path_factory.mktemp("run")
    data = yaml.safe_load((ROOT / "configs" / "ci_fabricated.yaml").read_text())
    data["probe"] = {"realtime": False, "points": 8, "return_every": 2}
    data["plant"]["hysteresis_kpa"] = 2.0
    path = tmp / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_config(path)
    summary = PROBE.run(cfg, {"truth": truth}, tmp / "probe.h5", RunContext())
    return cfg, summary, schema.read_probe(tmp / "probe.h5")


def test_probe_run_records_every_point_within_the_limits(run_output):
    cfg, summary, data = run_output
    # 8 design points, 4 returns, each followed by its hysteresis pair's dip and rise
    assert summary.status == "completed" and summary.points == 20 and summary.settled == 20
    P, S = data.points, data.stream
    # the design spans [0, u_max - the pressure sensors' tolerance] (true pressure <= u_max)
    ceiling = U_MAX - cfg.plant.sensor_tolerance_kpa
    want, phases = probe_sequence(3, ceiling, cfg.probe)
    assert np.allclose(P["command_kpa"], want) and list(P["phase"]) == phases
    assert S["command_kpa"].min() >= 0 and S["command_kpa"].max() <= ceiling
    assert np.all(np.diff(S["time_s"]) > 0) and set(S["point"]) == set(range(20))
    assert data.attrs["status"] == "completed" and data.attrs["simulated"]
    # the file names the robot's u_max and the ceiling apart, and calibrate takes it
    assert data.attrs["u_max_kpa"] == U_MAX and data.attrs["pressure_ceiling_kpa"] == ceiling < U_MAX
    from softnav.calibrate.fit import probe_set

    assert len(probe_set(cfg, data).pressure_kpa) == 12  # the design and return points (not the pairs)
    assert np.all(P["settle_s"] >= cfg.probe.min_hold_s) and np.all(P["settle_s"] <= cfg.probe.hold_max_s)


def test_probe_truth_relates_to_the_measurements_by_the_rig(run_output):
    cfg, _, data = run_output
    P = data.points
    dev = cfg.plant.deviations
    gain, _ = D.sensor_calibration(dev, 3)
    # the pump holds what its sensors read as the setpoint; the probe's TARE took the zero
    # offsets out (up to the mean of >= 16 readings of 0.05 kPa noise: 3 sd < 0.04 kPa), so
    # true = command / gain: the gain error remains (0.75 kPa at 50 kPa for 1.5 %)
    assert np.allclose(P["true_pressure_kpa"], P["command_kpa"] / gain, atol=0.04)
    assert np.allclose(P["pressure_kpa"], P["command_kpa"], atol=0.1)  # sensor noise 0.05 kPa, averaged
    # so the offsets the calibration should find (its truth) are the tare's residuals, not
    # the sensors' drawn offsets
    from softnav.calibrate.fit import rig_truth

    _, offset = D.sensor_calibration(dev, 3)
    truth = rig_truth(data.attrs["true_deviations_json"])
    residual = np.array([truth[f"offset_{k + 1}_kpa"] for k in range(3)])
    assert np.abs(residual).max() < 0.04 and np.abs(offset).max() > 0.2
    # the tracker reads the coil, c along the axis, in its frame: p_T = R (x + c a) + t
    R = D.rotation(dev.registration_rotation_deg)
    x, a = P["true_tip_position_mm"], P["true_tip_axis"]
    pred = (x + dev.coil_offset_mm * a) @ R.T + np.asarray(dev.registration_translation_mm)
    err = np.linalg.norm(P["tip_position_mm"] - pred, axis=1)
    n = np.array([(data.stream["point"] == k).sum() for k in range(len(err))])
    # window means of >= 15 readings of 0.5 mm RMS noise: ~0.13 mm; 0.5 mm is > 3.5 sigma
    assert np.all(err < 0.5) and np.all(n >= 15)
    assert 0.3 < np.median(P["position_std_mm"]) < 0.7  # the configured 0.5 mm RMS scatter


def test_returns_carry_the_hysteresis(run_output, truth):
    cfg, _, data = run_output
    P = data.points
    rig = D.RigPlant(FemPlant.from_file(truth), cfg.plant.deviations)
    h = cfg.plant.hysteresis_kpa
    rows = [
        i
        for i, ph in enumerate(P["phase"])
        if ph == "return" and np.all(np.diff(P["command_kpa"][i - 1 : i + 1], axis=0) < -h)
    ]
    assert rows
    for i in rows:  # approached from above: the play operator holds the body at p + h / 2
        lag, _ = rig.tip_pose(P["true_pressure_kpa"][i] + h / 2)
        none, _ = rig.tip_pose(P["true_pressure_kpa"][i])
        assert np.linalg.norm(P["true_tip_position_mm"][i] - lag) < 1e-3 * np.linalg.norm(lag - none)


def test_hysteresis_pairs_differ_by_the_band_in_one_chamber(run_output, truth):
    """The return and the rise after it: the same pressures, the dipped chamber approached
    from above and from below: the body sits at p_k + h / 2 and p_k - h / 2 (play operator,
    full band h), every other chamber where the return left it."""
    cfg, _, data = run_output
    P = data.points
    rig = D.RigPlant(FemPlant.from_file(truth), cfg.plant.deviations)
    h = cfg.plant.hysteresis_kpa
    rises = [i for i, ph in enumerate(P["phase"]) if ph == "rise"]
    assert len(rises) == 4 and all(list(P["phase"][i - 2 : i]) == ["return", "dip"] for i in rises)
    for i in rises:
        ret, dip = P["command_kpa"][i - 2], P["command_kpa"][i - 1]
        k = int(np.argmax(ret - dip))
        q = P["true_pressure_kpa"][i] + h / 2  # the return's chambers, approached from above
        q[k] -= h
        want, _ = rig.tip_pose(q)
        moved = np.linalg.norm(P["true_tip_position_mm"][i] - P["true_tip_position_mm"][i - 2])
        assert np.linalg.norm(P["true_tip_position_mm"][i] - want) < 1e-3 * moved


# ------------------------------------------------------------------ aborts
def test_ctrl_c_writes_the_partial_log_and_vents(tmp_path, truth, monkeypatch):
    cfg, _ = _cfg(tmp_path)
    original = ProbeRun.hold
    pumps = []

    def hold(self, index, row, target, phase):
        pumps.append(self)
        if index == 3:
            raise KeyboardInterrupt
        return original(self, index, row, target, phase)

    monkeypatch.setattr(ProbeRun, "hold", hold)
    with pytest.raises(ProbeAborted) as err:
        PROBE.run(cfg, {"truth": truth}, tmp_path / "probe.h5", RunContext())
    assert not (tmp_path / "probe.h5").exists()
    data = schema.read_probe(tmp_path / "probe.aborted.h5")
    assert data.attrs["status"] == "aborted" and "interrupted after 3" in data.attrs["message"]
    assert data.n_points == 3 and err.value.summary.points == 3


def test_a_device_fault_aborts_with_the_partial_log(tmp_path, truth, monkeypatch):
    cfg, _ = _cfg(tmp_path)
    from softnav.stages import probe as probe_stage

    original = probe_stage.ProbeStage._connect
    devices = []

    def connect(self, *args):
        out = original(self, *args)
        devices.append(out[1])
        return out

    monkeypatch.setattr(probe_stage.ProbeStage, "_connect", connect)
    original_hold = ProbeRun.hold

    def hold(self, index, row, target, phase):
        if index == 2:
            devices[0].pump.fail_sensor(1, float("nan"))  # the sensor dies: SENSOR fault, vent
        return original_hold(self, index, row, target, phase)

    monkeypatch.setattr(ProbeRun, "hold", hold)
    with pytest.raises(ProbeAborted):
        PROBE.run(cfg, {"truth": truth}, tmp_path / "probe.h5", RunContext())
    data = schema.read_probe(tmp_path / "probe.aborted.h5")
    # the pump vents at once on the fault, so the host meets either the refused setpoint or
    # the tip's jump back to rest first (here the jump: the vent is immediate)
    msg = data.attrs["message"]
    assert data.attrs["status"] == "aborted" and ("device" in msg or "pose_jump" in msg), msg
    assert devices[0].pump.fault.name == "SENSOR" and not devices[0].pump.armed  # latched, vented
    assert data.n_points == 2


def test_cli_probe_and_bad_input(tmp_path, truth):
    from softnav.cli import app

    _, path = _cfg(tmp_path, points=4, return_every=0)
    out = tmp_path / "p.h5"
    res = CliRunner().invoke(app, ["probe", str(path), "--truth", str(truth), "-o", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "4 of 4 points settled" in res.output and schema.read_probe(out).n_points == 4
    bad = yaml.safe_load(path.read_text())
    bad["probe"]["return_fraction"] = 1.5
    path.write_text(yaml.safe_dump(bad))
    res = CliRunner().invoke(app, ["probe", str(path), "--truth", str(truth), "-o", str(out)])
    assert res.exit_code == 2 and "probe.return_fraction = 1.5" in res.output and "Traceback" not in res.output


def test_fake_clock_keeps_the_device_safety(truth):
    """On the fake clock the firmware's watchdog still vents a silent host, in fake time."""
    from softnav.plant import protocol as P
    from softnav.plant.clients import PumpClient
    from softnav.plant.direct import DirectLink, FakeClock
    from softnav.plant.rig import make_devices

    cfg = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    fake = FakeClock()
    pump, tracker = make_devices(cfg, FemPlant.from_file(truth), clock=fake)
    fake.devices = [pump, tracker]
    client = PumpClient(DirectLink([pump, tracker]), 0, 0.05, u_max_kpa=U_MAX)
    client.hello()
    client.arm()
    client.set_pressure(np.array([30.0, 10.0, 0.0]))
    fake.sleep(0.5 * cfg.plant.watchdog_s)
    assert pump.armed and pump.true_pressure()[0] > 20.0
    fake.sleep(cfg.plant.watchdog_s)  # no heartbeat
    assert not pump.armed and pump.fault == P.FaultCode.WATCHDOG
    assert np.allclose(pump.true_pressure(), 0.0)  # vented
