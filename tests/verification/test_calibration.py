"""Calibration against independent references on the ci robot:

* the exact parameter sensitivities (dU/dtheta = -K^-1 dR/dtheta through the Kabsch tip
  pose, and the registration's analytic part) against central differences of whole,
  tightly converged FEM solves;
* the fit recovers known injected deviations (shear modulus, chamber gains, a rigid
  tracker registration and a coil offset) from noisy synthetic probe data, and its
  held-out prediction error drops to the noise level.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from softnav.calibrate.forward import Forward
from softnav.calibrate.params import Layout


def _tight(cfg, **cal):
    solver = cfg.solver.model_copy(update={"tol_displacement_mm": 1e-8, "tol_force": 1e-10, "max_newton": 40})
    return cfg.model_copy(update={"solver": solver, "calibrate": cfg.calibrate.model_copy(update=cal)})


# One chamber-geometry column of each kind (each column: two robots re-meshed and
# solved), and every column; both in the slow lane (the fast lane's budget).
SHAPE_ONE_PER_KIND = (
    "chamber_2_inner_radius_mm",  # chamber 2: near the slack switch at these pressures
    "chamber_1_wall_mm",
    "chamber_3_centre_radius_mm",
    "chamber_angle_contrast_1",
)


@pytest.mark.slow  # the fast lane's budget on the 20-node element
def test_sensitivities_match_central_differences_of_whole_solves(ci_config):
    cfg = _tight(
        ci_config,
        gains="absolute",
        pressure_offsets=True,
        fibre_modulus=True,
        bulk_modulus=True,
        registration_rotation_deg=(1.0, -2.0, 3.0),
        registration_translation_mm=(2.0, 1.0, -1.0),
        coil_offset_mm=1.5,
    )
    robot = cfg.robot.model_copy(update={"chamber_offsets_kpa": (0.3, -0.2, 0.1), "chamber_gains": (1.02, 0.98, 1.0)})
    cfg = cfg.model_copy(update={"robot": robot})
    p = np.array([[40.0, 10.0, 25.0]])
    fwd = Forward(cfg, p)
    L = Layout.from_config(cfg)
    x0 = np.zeros(L.size)
    pred = fwd.evaluate(L.P(x0), L.dP_dx(x0))
    assert pred.converged.all()
    h = 1e-4  # relative step of the moduli and gains; 1e-4 deg / mm of the registration
    fd_pos, fd_ax = np.zeros_like(pred.dpos), np.zeros_like(pred.daxis)
    for j in range(L.size):
        e = h * np.eye(L.size)[j]
        pp, pm = fwd.evaluate(L.P(x0 + e)), fwd.evaluate(L.P(x0 - e))
        assert pp.converged.all() and pm.converged.all()
        fd_pos[:, :, j] = (pp.position_mm - pm.position_mm) / (2 * h)
        fd_ax[:, :, j] = (pp.axis - pm.axis) / (2 * h)
    for name, exact, fd in (("position", pred.dpos, fd_pos), ("axis", pred.daxis, fd_ax)):
        # per parameter, relative to its largest entry (the axis does not depend on the
        # translation and the coil offset: those columns are exactly zero in the exact
        # derivative, and central differences of whole warm-started solves leave them at
        # the solver's round-off, ~1e-11, checked absolutely)
        zero = ~np.any(exact, axis=(0, 1))
        assert np.abs(fd[:, :, zero]).max(initial=0.0) < 1e-9, (name, "zero columns")
        scale = np.maximum(np.abs(fd).max(axis=(0, 1)), 1e-6)
        err = np.abs(exact - fd).max(axis=(0, 1)) / scale
        bad = {n: f"{e:.2e}" for n, e, z in zip(L.x_names, err, zero) if not z and not e < 2e-5}
        assert not bad, (name, bad)
    for name in ("translation_x_mm", "translation_y_mm", "translation_z_mm", "coil_offset_mm"):
        assert not np.any(pred.daxis[:, :, L.x_names.index(name)])
    # the sensitivities are not trivially small: mu and the gains move the tip by mm
    i_mu = L.x_names.index("shear_modulus_mpa")
    assert np.abs(pred.dpos[:, :, i_mu]).max() > 1.0


@pytest.mark.parametrize(
    "chosen",
    [
        pytest.param(SHAPE_ONE_PER_KIND, id="one_per_kind", marks=pytest.mark.slow),
        pytest.param(None, id="all", marks=pytest.mark.slow),
    ],
)
def test_shape_sensitivities_match_central_differences_of_whole_solves(ci_config, chosen):
    """The chamber-geometry columns (semi-analytic shape derivative: the residual
    differenced at fixed u between meshes built at theta +- h) against whole FEM solves of
    re-meshed robots. At [40, 10, 25] kPa chamber 2's rings sit near the slack switch, the
    case that fixed SHAPE_STEP (forward.py)."""
    cfg = _tight(
        ci_config, geometry=("inner_radius", "wall", "radial", "angle"), gains="none", material=False,
        registration=False, coil_offset=False,
    )  # fmt: skip
    p = np.array([[40.0, 10.0, 25.0]])
    fwd = Forward(cfg, p)
    L = Layout.from_config(cfg)
    assert len(L.x_names) == 11 and all(n.startswith("chamber_") for n in L.x_names)
    x0 = np.zeros(L.size)
    pred = fwd.evaluate(L.P(x0), L.dP_dx(x0))
    h = 1e-4  # mm (radii, wall) or deg (angle contrasts) of the re-meshed robots
    for j in range(L.size) if chosen is None else [L.x_names.index(n) for n in chosen]:
        e = h * np.eye(L.size)[j]
        pp, pm = fwd.evaluate(L.P(x0 + e)), fwd.evaluate(L.P(x0 - e))
        assert pp.converged.all() and pm.converged.all()
        fd_pos = (pp.position_mm - pm.position_mm) / (2 * h)
        fd_ax = (pp.axis - pm.axis) / (2 * h)
        err_p = np.abs(pred.dpos[0, :, j] - fd_pos[0]).max() / np.abs(fd_pos).max()
        err_a = np.abs(pred.daxis[0, :, j] - fd_ax[0]).max() / np.abs(fd_ax).max()
        assert err_p < 1e-4 and err_a < 1e-4, (L.x_names[j], err_p, err_a)
    # not trivially small: a tenth of a mm of chamber 1's core pin moves the tip ~1 mm
    assert np.abs(pred.dpos[0, :, 0]).max() > 5.0


@pytest.fixture(scope="module")
def synthetic_probe(ci_config, tmp_path_factory):
    from softnav.calibrate import synthetic
    from softnav.io.schema import write_probe

    truth = synthetic.Truth()
    path = tmp_path_factory.mktemp("probe") / "probe.h5"
    write_probe(path, synthetic.synthesize(ci_config, truth, 24, seed=0))
    return path, truth


@pytest.mark.slow
def test_calibration_recovers_known_deviations(ci_config, synthetic_probe, tmp_path):
    from softnav.config import load_config
    from softnav.hashing import section_hashes
    from softnav.stages import CALIBRATE
    from softnav.stages.base import RunContext
    from tests.conftest import ROOT

    path, truth = synthetic_probe
    out = tmp_path / "cal"
    ctx = RunContext(base_dir=ROOT / "configs", config_path=ROOT / "configs" / "ci.yaml")
    summary = CALIBRATE.run(ci_config, {"probe": path}, out, ctx)
    res = json.loads((out / "calibration.json").read_text())
    par, reg, rms = res["parameters"], res["registration"], res["prediction_rms_mm"]
    mu = par["shear_modulus_mpa"]
    # injected: mu x 1.08 (0.04104 MPa), gains 1.04 / 0.97 / 0.9913, 1.5 / -2 / 2.5 deg,
    # 3 / -2 / 1.5 mm, coil 2 mm; noise 0.05 mm, 0.05 deg, 0.02 kPa
    assert mu["truth"] == pytest.approx(0.038 * 1.08)
    assert abs(mu["relative_error"]) < 0.005 and abs(mu["value"] - mu["truth"]) < 5 * mu["std"] + 1e-5
    for k, g in enumerate(truth.gains):
        assert par[f"gain_{k + 1}"]["value"] == pytest.approx(g, abs=0.005)
    assert reg["translation_error_mm"] < 0.1 and reg["rotation_error_deg"] < 0.05
    assert abs(reg["coil_offset_error_mm"]) < 0.1
    # before: the nominal model in the tracker frame as configured (identity registration)
    assert rms["held_out_before"] > 3.0 and rms["held_out_after"] < 0.1
    assert res["registration_only_rms_mm"]["held_out"] > 3 * rms["held_out_after"]
    assert summary.held_out_points == 6 and summary.fit_points == 18
    # no hysteresis in the synthetic robot and no pairs in its probe: the sequence fit of the
    # band (softnav.calibrate.hysteresis) must not invent one
    band = par["hysteresis_band_kpa"]
    assert res["hysteresis"]["method"] == "sequence" and band["value"] < 4 * band["std"] + 0.02
    # calibrated.yaml: the fitted values only, over the config (extends:), which loads as a
    # valid config with the same plant and the fitted values in
    written = yaml.safe_load((out / "calibrated.yaml").read_text())
    assert set(written) <= {"extends", "overlay_of", "robot", "sweep", "calibrate", "track"}
    # the held-out prediction RMS: the tracker checks' model uncertainty (softnav.control.monitor)
    assert written["track"] == {"model_error_mm": pytest.approx(rms["held_out_after"])}
    assert "controller" not in written and "plant" not in written and "geometry" not in written["robot"]
    cal = load_config(out / "calibrated.yaml")
    assert section_hashes(cal, ["plant"]) == section_hashes(ci_config, ["plant"])
    assert cal.robot.material.shear_modulus_mpa == pytest.approx(mu["value"])
    assert cal.robot.chamber_gains is not None and cal.sweep.symmetry_copies is False
    assert (out / "fig7_calibration.png").stat().st_size > 10_000 and (out / "fig7_calibration.pdf").exists()


@pytest.mark.slow
def test_the_parallel_forward_solves_what_the_serial_one_does(ci_config):
    """The calibration's two solver processes (each owning every other point, with its
    warm starts and parameter predictor) against one serial Forward: the same predictions
    and sensitivities to the solver's tolerance, at the start and after a parameter step."""
    from softnav.calibrate.forward import ParallelForward

    cfg = _tight(ci_config, pressure_offsets=True)
    p = np.array([[40.0, 10.0, 25.0], [5.0, 30.0, 0.0], [20.0, 0.0, 45.0], [30.0, 30.0, 10.0]])
    L = Layout.from_config(cfg)
    serial = Forward(cfg, p)
    tips = []
    with ParallelForward(cfg, p) as par:
        for x in (np.zeros(L.size), 0.05 * np.arange(1, L.size + 1) / L.size):
            a = serial.evaluate(L.P(x), L.dP_dx(x), [3, 0, 2, 1])
            b = par.evaluate(L.P(x), L.dP_dx(x), [3, 0, 2, 1])
            assert a.converged.all() and b.converged.all()
            assert np.abs(a.position_mm - b.position_mm).max() < 1e-6
            assert np.abs(a.axis - b.axis).max() < 1e-8
            scale = np.abs(a.dpos).max(axis=(0, 1)) + 1e-9
            assert (np.abs(a.dpos - b.dpos).max(axis=(0, 1)) / scale).max() < 1e-5
            tips.append(b.position_mm)
    # the parameter step moved the tips: the second evaluation is no copy of the first
    assert np.abs(tips[1] - tips[0]).max() > 0.05
