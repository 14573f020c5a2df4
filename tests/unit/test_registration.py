"""The host's tracker registration inverts the simulated tracker's exactly."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from softnav.config import load_config
from softnav.control.registration import Registration
from softnav.plant.deviations import SensorFrame, rotation


def _calibrated(rot, trans, coil):
    """configs/ci.yaml with a calibrated registration and coil offset."""
    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "ci.yaml")
    update = {"registration_rotation_deg": rot, "registration_translation_mm": trans, "coil_offset_mm": coil}
    return cfg.model_copy(update={"calibrate": cfg.calibrate.model_copy(update=update)})


def test_host_registration_inverts_the_simulated_tracker():
    rot, trans, coil = (1.5, -0.7, 2.0), (3.0, -4.0, 12.5), 2.5
    reg = Registration.from_config(_calibrated(rot, trans, coil))
    assert not reg.is_identity
    tracker = SensorFrame(rotation(rot), np.array(trans), coil)  # the device side's own code
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=3) * 30 + [0, 0, 60]
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        xt, at = tracker(x, a)
        xr, ar = reg.to_robot(xt, at)
        np.testing.assert_allclose(xr, x, atol=1e-12)
        np.testing.assert_allclose(ar, a, atol=1e-14)
        np.testing.assert_allclose(np.concatenate(reg.to_tracker(x, a)), np.concatenate([xt, at]), atol=1e-12)


def test_an_uncalibrated_config_has_the_identity():
    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "ci.yaml")
    assert Registration.from_config(cfg).is_identity


def test_the_model_carried_into_the_lab_frame_meets_the_coil_corrected_reading():
    """lookup puts the calibrated model into the tracker frame and the loop takes only the
    coil offset off a reading: both must land on the same pose, checked against the
    simulated tracker's own code (SensorFrame), sensitivities by finite differences."""
    from dataclasses import dataclass

    rot, trans, coil = (0.8, -1.2, 0.5), (2.0, -1.0, 4.0), 2.0
    reg = Registration.from_config(_calibrated(rot, trans, coil))
    tracker = SensorFrame(rotation(rot), np.array(trans), coil)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(4, 3)) * 20 + [0, 0, 60]
    a = rng.normal(size=(4, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    J = rng.normal(size=(4, 3, 3))
    lab = reg.model_to_lab({"tip_position_mm": x, "tip_axis": a, "dpos_du": J, "daxis_du": J})

    @dataclass
    class Pose:
        position_mm: np.ndarray
        axis: np.ndarray

    for i in range(4):
        got = reg.reading(Pose(*tracker(x[i], a[i])))
        np.testing.assert_allclose(got.position_mm, lab["tip_position_mm"][i], atol=1e-12)
        np.testing.assert_allclose(got.axis, lab["tip_axis"][i], atol=1e-14)
        h = 1e-6  # d/du of the tracker's view of x + J du, along chamber 0
        xp = tracker(x[i] + h * J[i][:, 0], a[i])[0] - coil * tracker(x[i], a[i])[1]
        np.testing.assert_allclose((xp - lab["tip_position_mm"][i]) / h, lab["dpos_du"][i][:, 0], atol=1e-6)
