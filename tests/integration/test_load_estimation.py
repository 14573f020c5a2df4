"""The tip force estimated online on the ci robot (controller.load_estimation) against the
simulated robot's true load (plant.tip_load): the FEM sweep of configs/ci.yaml (with its
exact tip compliance) is both the controller's table and the simulated robot's truth, i.e.
a calibrated model (the simulated robot keeps its own pump, hysteresis and tracker noise).
A 20 mN lateral force from t = 3 s, two loops of the ci figure-eight at 50 Hz, fake clock.

The issue's targets: the estimate's RMS <= 4 mN before the load and its error RMS <= 4 mN
from 1 s after it, while the run tracks (measured RMS <= 2.5 mm). The model carries the
play band the ci calibration fitted (calibrate.hysteresis_kpa 0.477 kPa, the rig's 0.5;
results/reference/ci/report/stats.json). Measured on the 20-node element: 2.07 and
2.57 mN, 1.40 mm; without the band 3.56 and 4.10 mN (the plant's hysteresis read as a
force). With the ci plant's 10 % stiffer body instead (plant.shear_modulus_scale 1.1, an
uncalibrated model) the model's error is read as a force: 12.6 and 12.9 mN
(`python benchmarks/bench_load_estimate.py`, docs/controller.md, "Load estimation")."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from softnav.config import Config, load_config
from softnav.io import schema
from softnav.stages import LOOKUP, SWEEP, TRACK
from softnav.stages.base import RunContext

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ci_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("loads") / "sweep.h5"
    SWEEP.run(load_config(ROOT / "configs" / "ci.yaml"), {}, out, RunContext(workers=2, resume=False))
    return out


@pytest.mark.slow  # the ci sweep (~50 s on 2 workers) and a 400-step track
def test_lateral_tip_load_is_estimated_while_tracking(tmp_path, ci_sweep):
    cfg = load_config(ROOT / "configs" / "ci.yaml")
    LOOKUP.run(cfg, {"sweep": ci_sweep}, tmp_path / "lookup.h5", RunContext())
    d = cfg.model_dump()
    d["controller"]["load_estimation"] = True
    d["plant"]["tip_load"] = {"force_n": [0.0, 0.02, 0.0], "start_s": 3.0}
    d["trajectory"]["loops"] = 2
    d["track"]["realtime"] = False
    stats = json.loads((ROOT / "results" / "reference" / "ci" / "report" / "stats.json").read_text())
    band = stats["calibration"]["parameters"]["hysteresis_band_kpa"]["value"]
    assert abs(band - 0.5) < 0.05  # the calibration's fit of the rig's band
    d["calibrate"] = dict(d.get("calibrate", {}), hysteresis_kpa=band)
    loaded = Config.model_validate(d)
    out = tmp_path / "track.h5"
    inputs = {"lookup": tmp_path / "lookup.h5", "truth": ci_sweep}
    info = TRACK.run(loaded, inputs, out, RunContext())
    assert info.status == "completed"
    s = schema.read_track(out).steps
    t, est, true = s["time_s"], s["force_estimate_n"], s["true_tip_force_n"]
    # the load acts 3 s after the plant's clock started (the rig's construction); the log's
    # t = 0 is the arming, after the session's TARE wait (>= 0.25 s vented), so the onset is
    # up to that wait earlier in the log's time
    on = t[np.flatnonzero(np.any(true != 0.0, axis=1))[0]]
    assert 2.5 <= on <= 3.01, on
    assert np.all(true[t < on] == 0.0) and np.allclose(true[t >= on], [0.0, 0.02, 0.0])
    before, after = t < on, t > on + 1.0

    def rms(x):
        return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))

    assert rms(est[before]) <= 0.004
    assert rms(est[after] - true[after]) <= 0.004
    cov = s["force_covariance_n2"]
    assert cov.shape == (len(t), 3, 3) and np.all(np.linalg.eigvalsh(cov) > -1e-12)
    tracking = np.array([st != "approach" for st in s["status"]])
    err = s["error_mm"][tracking][10:]
    assert float(np.sqrt(np.mean(err**2))) <= 2.5
    # no wall in the ci sphere: no contact reported
    assert not s["contact_detected"].any()


@pytest.mark.slow  # shares the ci sweep; a short track
def test_a_push_from_the_wall_above_the_limit_stops_safe(tmp_path, ci_sweep):
    """A sphere whose wall is nearest the tip along +y (centre 80 mm off the axis): a 0.1 N
    tip force along -y (the wall's inward normal there) is a contact; above a 0.05 N limit
    the host stops with ``contact_force``, vented, the log written."""
    from softnav.stages.track import TrackAborted

    d = load_config(ROOT / "configs" / "ci.yaml").model_dump()
    d["cavity"] = {"shape": "sphere", "diameter_mm": 230.0, "center_mm": [0.0, -80.0, 60.0]}
    d["controller"].update(load_estimation=True, max_contact_force_n=0.05)
    d["plant"]["tip_load"] = {"force_n": [0.0, -0.1, 0.0], "start_s": 0.0}
    d["track"].update(realtime=False, max_steps=100)
    cfg = Config.model_validate(d)
    LOOKUP.run(cfg, {"sweep": ci_sweep}, tmp_path / "lookup.h5", RunContext())
    out = tmp_path / "track.h5"
    with pytest.raises(TrackAborted) as exc:
        TRACK.run(cfg, {"lookup": tmp_path / "lookup.h5", "truth": ci_sweep}, out, RunContext())
    summary = exc.value.summary
    assert summary.status == "contact_force"
    data = schema.read_track(summary.output)
    s = data.steps
    assert s["contact_detected"][-1] and np.linalg.norm(s["force_estimate_n"][-1]) > 0.05
    assert "vent" in list(data.events["kind"])


@pytest.mark.slow  # shares the ci sweep; two 400-step tracks
def test_in_open_loop_the_estimate_keeps_a_load_from_bending_the_path(tmp_path, ci_sweep):
    """``--open-loop``: the controller acts on its model's pose, not the tracker's. Under the
    20 mN load the model's pose is wrong by ~1 mm at the tip, ~7 mm at the pointing point;
    with load_estimation the forward map is the pose under the estimate. Measured: true
    RMS from 1 s after the load 0.76 mm with the estimate, 6.75 mm without."""
    cfg = load_config(ROOT / "configs" / "ci.yaml")
    LOOKUP.run(cfg, {"sweep": ci_sweep}, tmp_path / "lookup.h5", RunContext())
    rms = {}
    for estimate in (True, False):
        d = cfg.model_dump()
        d["controller"]["load_estimation"] = estimate
        d["plant"]["tip_load"] = {"force_n": [0.0, 0.02, 0.0], "start_s": 3.0}
        d["trajectory"]["loops"] = 2
        d["track"]["realtime"] = False
        out = tmp_path / f"track-{estimate}.h5"
        inputs = {"lookup": tmp_path / "lookup.h5", "truth": ci_sweep}
        info = TRACK.run(Config.model_validate(d), inputs, out, RunContext(open_loop=True))
        assert info.status == "completed"
        s = schema.read_track(out).steps
        after = (s["time_s"] > 4.0) & np.array([st != "approach" for st in s["status"]])
        rms[estimate] = float(np.sqrt(np.mean(s["true_error_mm"][after] ** 2)))
    assert rms[True] < 1.5 and rms[True] < 0.3 * rms[False], rms


@pytest.mark.slow  # shares the ci sweep; two 200-step tracks against the plant's FEM with the wall (~90 s)
def test_against_the_wall_the_qp_holds_the_push_at_the_limit(tmp_path, ci_sweep):
    """plant.contact: the ci plant (the model's own material) solves its FEM with a wall
    1.5-3 mm from its side at rest (configs/studies/interaction.yaml's "lumen"); the
    figure-eight's -x half presses the body on it. With the default 0.4 N limit the path's
    push stays far below it; with a 0.05 N limit below that push, the QP's force row holds
    the estimated push under the limit (the run completes, no safe stop), and the true wall
    force ends near the limit (the estimate lags it by a few mN)."""
    cfg = load_config(ROOT / "configs" / "ci.yaml")
    peak = {}
    for limit in (0.4, 0.05):
        d = cfg.model_dump()
        d["cavity"] = {"shape": "sphere", "diameter_mm": 600.0, "center_mm": [286.0, 0.0, 30.0]}
        d["controller"].update(load_estimation=True, max_contact_force_n=limit)
        d["plant"].update(contact=True, shear_modulus_scale=1.0)
        d["track"]["realtime"] = False
        run = Config.model_validate(d)
        LOOKUP.run(run, {"sweep": ci_sweep}, tmp_path / "lookup.h5", RunContext())  # targets on the lumen
        out = tmp_path / f"track-{limit}.h5"
        inputs = {"lookup": tmp_path / "lookup.h5", "truth": ci_sweep}
        info = TRACK.run(run, inputs, out, RunContext())
        assert info.status == "completed"
        data = schema.read_track(out)
        s = data.steps
        wall = np.linalg.norm(s["true_contact_force_n"], axis=1)
        assert s["true_contact_force_n"].shape == (len(s["time_s"]), 3)
        assert np.all(np.linalg.norm(s["true_tip_force_n"], axis=1) == 0.0)  # no tip load here
        assert (wall > 0).any() and s["contact_detected"].any()
        # detection (3 sigma along the normal, sigma ~2.5 mN): every push above 4 sigma is
        # reported, and a free body at most on the step after it leaves the wall (the lag)
        det = s["contact_detected"]
        assert det[wall > 0.01].all()
        assert np.count_nonzero(det & (wall == 0)) <= 2
        assert data.attrs["plant_contact_failures"] == 0
        peak[limit] = float(wall.max())
    assert peak[0.4] < 0.4 and peak[0.4] > 1.5 * 0.05  # the path's own push: far below 0.4, above 0.05
    assert 0.8 * 0.05 <= peak[0.05] <= 1.1 * 0.05
