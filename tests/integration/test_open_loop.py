"""`softnav track --open-loop` (feedforward) on the fake clock: the controller acts on its
model's pose, never on the tracker's. Constant-curvature model and plant (no FEM)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from softnav.config import load_config
from softnav.control.openloop import ModelPose
from softnav.io import schema
from softnav.lookup.targets import load_table
from softnav.plant.fem_plant import FemPlant
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP, TRACK
from softnav.stages.base import RunContext

ROOT = Path(__file__).resolve().parents[2]
U_MAX = 55.0
#: the ideal rig of configs/ci_fabricated.yaml: every deviation 0 (noise and hysteresis too)
IDEAL = dict(
    chamber_radius_sd_mm=0,
    wall_sd_mm=0,
    chamber_position_sd_mm=0,
    wrap_pitch_sd_mm=0,
    mount_tilt_deg=[0, 0, 0],
    mount_offset_mm=[0, 0, 0],
    registration_rotation_deg=[0, 0, 0],
    registration_translation_mm=[0, 0, 0],
    coil_offset_mm=0,
    sensor_gain_sd=0,
    sensor_offset_sd_kpa=0,
    tubing_compliance_mm3_per_kpa=0,
    trapped_air_mm3=0,
)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("openloop")
    schema.write_sweep(d / "model.h5", pcc_sweep_data(U_MAX, 15))
    schema.write_sweep(d / "truth.h5", pcc_sweep_data(U_MAX, 21))  # the same robot, sampled finer
    cfg = load_config(ROOT / "configs" / "ci.yaml")
    LOOKUP.run(cfg, {"sweep": d / "model.h5"}, d / "lookup.h5", RunContext())
    return d


def _cfg(d: Path, **deviations):
    data = yaml.safe_load((ROOT / "configs" / "ci_fabricated.yaml").read_text())
    data["track"]["realtime"] = False
    data["trajectory"].update(points_per_loop=120)
    data["plant"].update(hysteresis_kpa=0.0, position_noise_mm=0.0, axis_noise_deg=0.0, sensor_noise_kpa=0.0)
    data["plant"]["deviations"] = {**IDEAL, **deviations}
    path = d / f"c{len(deviations)}.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_config(path)


def _run(d: Path, cfg, open_loop: bool, name: str):
    ctx = RunContext(open_loop=open_loop)
    summary = TRACK.run(cfg, {"lookup": d / "lookup.h5", "truth": d / "truth.h5"}, d / name, ctx)
    assert summary.status == "completed"
    return summary, schema.read_track(d / name)


def test_model_pose_reproduces_the_model(files):
    """The forward map of the table against the model's own (finer) samples off its grid."""
    cavity_cfg = load_config(ROOT / "configs" / "ci.yaml")
    from softnav.geometry.cavity import cavity_from_config

    table = load_table(files / "lookup.h5", cavity_from_config(cavity_cfg.cavity))
    model = ModelPose(table)
    fine = FemPlant.from_file(files / "truth.h5")  # the same PCC robot, 21 x 21 per sector
    rng = np.random.default_rng(0)
    err = []
    for _ in range(40):
        u = rng.uniform(0, U_MAX, 3)
        x, _ = model(u)
        y, _ = fine.tip_pose(u)
        err.append(np.linalg.norm(x - y))
    # first order from samples 3.9 kPa apart: the error is the curvature term (measured
    # 0.08 mm RMS; the tip moves ~0.4 mm per kPa)
    assert np.sqrt(np.mean(np.square(err))) < 0.2


def test_open_loop_ignores_the_tracker(files):
    """A tracker registered 20 mm off: the closed loop follows the wrong frame, the open loop
    does not see it (same true error as with a perfect tracker)."""
    good = _cfg(files)
    off = _cfg(files, registration_translation_mm=[20.0, 0.0, 0.0])
    s_good, d_good = _run(files, good, True, "open_good.h5")
    s_off, d_off = _run(files, off, True, "open_off.h5")
    s_cl, _ = _run(files, off, False, "closed_off.h5")
    assert np.allclose(d_good.steps["command_kpa"], d_off.steps["command_kpa"], atol=1e-9)
    assert s_off.true_rms_error_mm == pytest.approx(s_good.true_rms_error_mm, abs=1e-9)
    # the same robot as the model: only the table's interpolation is left (measured 0.11 mm)
    assert s_good.true_rms_error_mm < 0.3
    assert s_cl.true_rms_error_mm > 10.0  # the closed loop put the tracker's frame on the path
    assert d_off.attrs["open_loop"] and d_off.steps["command_kpa"].max() <= U_MAX
    assert d_off.steps["command_kpa"].min() >= 0.0
