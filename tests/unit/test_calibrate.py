"""softnav.calibrate without FEM solves: the registration's derivatives, the parameter map,
config rules and the one-line errors of ``softnav calibrate`` for bad probe files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from softnav.calibrate import rigid
from softnav.calibrate.params import Layout
from softnav.cli import app
from softnav.config import Config, load_config
from softnav.errors import ConfigError


def test_rotation_derivative_matches_central_differences():
    rng = np.random.default_rng(3)
    for _ in range(5):
        w, v = rng.normal(0, 0.5, 3), rng.normal(0, 10, 3)
        J = rigid.d_rotate(w, v)
        h = 1e-6
        fd = np.column_stack(
            [(rigid.rotation(w + h * e) @ v - rigid.rotation(w - h * e) @ v) / (2 * h) for e in np.eye(3)]
        )
        assert np.allclose(J, fd, rtol=0, atol=1e-7 * np.linalg.norm(v))


def test_rotation_is_rodrigues_and_log_inverts_it():
    w = np.array([0.3, -0.2, 0.5])
    R = rigid.rotation(w)
    a = np.linalg.norm(w)
    # rotation about w by |w|: w is fixed, a perpendicular vector turns by |w|
    assert np.allclose(R @ w, w)
    p = np.cross(w, [1.0, 0, 0])
    assert np.isclose(np.dot(R @ p, p) / np.dot(p, p), np.cos(a))
    assert np.allclose(rigid.log_rotation(R), w)


def test_fit_rigid_recovers_a_known_map():
    rng = np.random.default_rng(0)
    X = rng.normal(0, 20, (12, 3))
    w, t = np.radians([2.0, -1.0, 3.0]), np.array([3.0, -2.0, 1.0])
    wf, tf = rigid.fit_rigid(X, X @ rigid.rotation(w).T + t)
    assert np.allclose(wf, w, atol=1e-12) and np.allclose(tf, t, atol=1e-10)


def _cfg(ci_config, **cal) -> Config:
    return ci_config.model_copy(update={"calibrate": ci_config.calibrate.model_copy(update=cal)})


@pytest.mark.parametrize("gains", ["relative", "absolute", "none"])
def test_parameter_map_derivative_and_relative_gains(ci_config, gains):
    cfg = _cfg(ci_config, gains=gains, fibre_modulus=True, bulk_modulus=True)
    L = Layout.from_config(cfg)
    x = np.random.default_rng(1).normal(0, 0.1, L.size)
    D, h = L.dP_dx(x), 1e-6
    fd = np.column_stack([(L.P(x + h * e) - L.P(x - h * e)) / (2 * h) for e in np.eye(L.size)])
    assert np.allclose(D, fd, rtol=1e-6, atol=1e-9)
    g = L.P(x)[6:9]
    if gains == "relative":  # N - 1 contrasts: the geometric mean of the gains stays 1
        assert sum(n.startswith("gain_contrast") for n in L.x_names) == 2
        assert np.isclose(np.prod(g), 1.0) and not np.allclose(g, 1.0)
    elif gains == "none":
        assert np.all(g == 1.0)
    # neo-Hooke reports mu = 2 C10
    names, A = L.quantities()
    assert np.isclose((A @ L.P0)[names.index("shear_modulus_mpa")], ci_config.robot.material.shear_modulus_mpa)


def test_calibrated_config_round_trip_keeps_plant(ci_config):
    L = Layout.from_config(ci_config)
    P = L.P0.copy()
    P[0] *= 1.1
    P[6:9] = [1.02, 0.99, 0.99]
    new = L.apply(ci_config, P)
    again = Config.model_validate(new.model_dump(mode="json"))
    assert again.robot.chamber_gains == (1.02, 0.99, 0.99)
    assert again.sweep.symmetry_copies is False
    assert np.isclose(again.robot.material.shear_modulus_mpa, 1.1 * ci_config.robot.material.shear_modulus_mpa)
    assert again.plant == ci_config.plant


def test_chamber_geometry_through_the_layout_and_the_rig_truth(ci_config):
    """The geometry entries of P are the chambers' absolute dimensions: the nominal layout
    leaves robot.geometry untouched (bit for bit: no symmetry break), a moved chamber lands
    in robot.geometry.chambers as the deviation the mesh builder adds, and the rig truth of a
    fabricated plant names the same absolute values the plant's own robot has."""
    import json

    from softnav.calibrate.fit import rig_truth
    from softnav.calibrate.params import GEOM_KEYS, geometry_vector
    from softnav.plant.deviations import sensor_calibration, truth_record, truth_robot

    cfg = _cfg(ci_config, geometry=("radial", "angle"))
    L = Layout.from_config(cfg)
    assert L.apply(cfg, L.P0).robot.geometry == cfg.robot.geometry  # no chambers written
    x = np.zeros(L.size)
    x[L.x_names.index("chamber_2_centre_radius_mm")] = 0.12
    x[L.x_names.index("chamber_angle_contrast_1")] = 0.5
    new = Config.model_validate(L.apply(cfg, L.P(x)).model_dump(mode="json"))
    ch = new.robot.geometry.chambers
    assert ch is not None and np.isclose(ch[1].radial_mm, 0.12) and ch[0].radial_mm == 0.0
    angles = np.array([c.angle_deg for c in ch])
    assert np.isclose(angles.sum(), 0.0) and np.abs(angles).max() > 0.1  # a contrast: the mean held
    assert new.sweep.symmetry_copies is False
    from tests.conftest import ROOT

    fab = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    truth = rig_truth(json.dumps(truth_record(fab)))
    G = geometry_vector(truth_robot(fab).geometry)
    for k in range(3):
        for j, key in enumerate(GEOM_KEYS):
            assert truth[f"chamber_{k + 1}_{key}"] == G[k, j]
    _, offset = sensor_calibration(fab.plant.deviations, 3)
    assert [truth[f"offset_{k + 1}_kpa"] for k in range(3)] == offset.tolist()
    assert np.abs(G - geometry_vector(fab.robot.geometry)).max() > 0.05  # the drawn moulding errors


def test_config_rules_for_chamber_gains(tmp_path, ci_config):
    d = ci_config.model_dump(mode="json")
    d["robot"]["chamber_gains"] = [1.0, 1.0]
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="chamber_gains"):
        load_config(p)
    d["robot"]["chamber_gains"] = [1.0, 1.1, 1.0]
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ConfigError, match="symmetry_copies"):
        load_config(p)
    d["sweep"]["symmetry_copies"] = False
    p.write_text(yaml.safe_dump(d))
    assert load_config(p).robot.chamber_gains == (1.0, 1.1, 1.0)


def _fake_probe(path, n_chambers=3, m=30, u_max=55.0):
    from softnav.io.schema import PROBE_FIELDS, PROBE_STREAM_FIELDS, ProbeData, write_probe

    rng = np.random.default_rng(0)

    def col(spec, rows):
        dtype, trailing = spec
        shape = (rows, *(n_chambers if d == "N" else d for d in trailing))
        if dtype == "str":
            return np.array(["design"] * rows, dtype=object)
        return rng.uniform(0, u_max, shape).astype(dtype)

    pts = {k: col(v, m) for k, v in PROBE_FIELDS.items()}
    pts["settled"] = np.ones(m, np.int8)
    stream = {k: col(v, 0) for k, v in PROBE_STREAM_FIELDS.items()}
    attrs = dict(config_sha256="x", link="fake", status="complete", message="", design="fake", seed=0, simulated=1)
    write_probe(path, ProbeData(pts, stream, dict(attrs, u_max_kpa=u_max, n_chambers=n_chambers)))


def _cli(*args):
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, [ln for ln in res.output.splitlines() if ln.strip()]


def test_calibrate_refuses_bad_probe_files_in_one_line(tmp_path):
    from tests.conftest import ROOT

    ci = ROOT / "configs" / "ci.yaml"
    other = tmp_path / "four.h5"
    _fake_probe(other, n_chambers=4)
    code, lines = _cli("calibrate", ci, "--probe", other, "-o", tmp_path / "out")
    assert code == 2 and len(lines) == 1 and "n_chambers = 4" in lines[0], lines
    few = tmp_path / "few.h5"
    _fake_probe(few, m=6)
    code, lines = _cli("calibrate", ci, "--probe", few, "-o", tmp_path / "out")
    assert code == 2 and len(lines) == 1 and "need at least" in lines[0], lines
    code, lines = _cli("calibrate", ci, "--probe", tmp_path / "missing.h5", "-o", tmp_path / "out")
    assert code == 2 and len(lines) == 1 and "missing.h5" in lines[0], lines
    umax = tmp_path / "umax.h5"
    _fake_probe(umax, u_max=100.0)
    code, lines = _cli("calibrate", ci, "--probe", umax, "-o", tmp_path / "out")
    assert code == 2 and len(lines) == 1 and "u_max_kpa = 100.0" in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_lwr_is_exact_on_affine_data_and_converges_on_smooth_data():
    from softnav.calibrate.lwr import LWR

    rng = np.random.default_rng(2)
    x = rng.random((40, 3))
    A, b = rng.normal(size=(3, 2)), rng.normal(size=2)
    model = LWR.fit(x, x @ A + b, ridge=0.0)  # locally affine models reproduce an affine map
    q = rng.random((10, 3))
    assert np.allclose(model.predict(q), q @ A + b, atol=1e-9)

    def f(x):
        return np.column_stack([np.sin(2 * x[:, 0]) + x[:, 1] ** 2, np.cos(x[:, 2])])

    errs = []
    for m in (20, 80, 320):
        xs = rng.random((m, 3))
        errs.append(np.sqrt(np.mean((LWR.fit(xs, f(xs)).predict(q) - f(q)) ** 2)))
    assert errs[2] < errs[0] / 4, errs


@pytest.mark.slow
def test_a_calibrated_plain_config_builds_its_simulated_robot(ci_config, tmp_path):
    """`softnav calibrate` of configs/ci.yaml writes unequal chamber gains and
    sweep.symmetry_copies: false; the simulated robot of a config without plant.robot is
    the model's robot, so its truth sweep must then solve every sector (issue 26: it solved
    sweep.chambers only, and the plant refused sector 1 with its 5 single-chamber samples)."""
    from softnav.stages.base import RunContext
    from softnav.stages.track import truth_plant

    small = ci_config.model_copy(update={"sweep": ci_config.sweep.model_copy(update={"points_per_axis": 3})})
    L = Layout.from_config(small)
    P = L.P0.copy()
    P[6:9] = [1.02, 0.99, 0.99]  # what a calibration of the plain config fits
    calibrated = L.apply(small, P)
    assert calibrated.plant.robot is None and calibrated.sweep.symmetry_copies is False
    plant, _ = truth_plant(calibrated, None, tmp_path, RunContext(workers=1, progress=False))
    # every sector its own 3 x 3 grid (the two single-chamber edges shared), none copied
    assert plant.info["samples_per_sector"] == [9, 9, 9]
    # each chamber alone bends the robot as much as the others, 120 deg from them
    tips = []
    for k in range(3):
        p = np.zeros(3)
        p[k] = 0.8 * ci_config.robot.u_max_kpa
        tips.append(plant.tip_pose(p)[0][:2])
    tips = np.array(tips)
    r = np.linalg.norm(tips, axis=1)
    assert r.min() > 5.0 and r.max() < 1.1 * r.min(), r
    cosines = [tips[k] @ tips[(k + 1) % 3] / (r[k] * r[(k + 1) % 3]) for k in range(3)]
    assert np.allclose(cosines, -0.5, atol=0.05), cosines


def _gp_residuals(rng, u, white, disc, length):
    """One draw of the noise model's residual vector (6 m,) at the scaled pressures u (m, N)."""
    from softnav.calibrate.noise import NoiseModel

    C = NoiseModel(white, disc, length).covariance(u)
    return np.linalg.cholesky(C) @ rng.standard_normal(len(C))


@pytest.mark.slow
def test_reml_recovers_a_known_discrepancy():
    """Residuals drawn from white noise plus a smooth Gaussian-process discrepancy of known
    amplitude and length scale (in the six channels of 80 probe points): REML with a random
    fixed-effect design finds them back."""
    from softnav.calibrate.noise import fit_noise

    rng = np.random.default_rng(3)
    u = rng.uniform(0, 1, (80, 3))
    J = rng.standard_normal((480, 6))
    errs = []
    for _ in range(3):
        e = _gp_residuals(rng, u, (0.04, 0.09), (1.0, 0.25), 0.35)
        nm = fit_noise(e, J, u)
        errs.append([nm.white[0] / 0.04, nm.white[1] / 0.09, nm.discrepancy[0] / 1.0, nm.discrepancy[1] / 0.25])
        assert 0.2 < nm.length < 0.6, nm
    ratio = np.exp(np.mean(np.log(errs), axis=0))  # geometric mean over the draws
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


@pytest.mark.slow
def test_the_discrepancy_term_makes_the_std_cover_and_white_noise_does_not():
    """A linear model y = J b + discrepancy + noise, the discrepancy smooth over pressure
    (many replicates, the truth b known): the generalised least squares with the REML noise
    model covers b within 3 std in >= 95 % of the parameters, ordinary least squares with
    the Birge-ratio std (the earlier noise model) in fewer than 85 %."""
    from softnav.calibrate.noise import fit_noise

    rng = np.random.default_rng(11)
    m, n = 40, 4
    u = rng.uniform(0, 1, (m, 3))
    # smooth columns of pressure, as the pose sensitivities are
    basis = np.column_stack([np.ones(m), u, u[:, :1] * u[:, 1:2]])[:, :n]
    J = np.kron(basis, np.ones((6, 1))) * rng.uniform(0.5, 1.5, (6 * m, 1))
    gls, ols = [], []
    for _ in range(30):
        e = _gp_residuals(rng, u, (0.01, 0.01), (1.0, 1.0), 0.5)
        b, *_ = np.linalg.lstsq(J, e, rcond=None)  # truth 0
        r = e - J @ b
        s2 = r @ r / (6 * m - n)
        ols.append(np.abs(b) / np.sqrt(np.diag(s2 * np.linalg.inv(J.T @ J))))
        nm = fit_noise(r, J, u)
        W = nm.whitener(u)
        Jw = W @ J
        bg, *_ = np.linalg.lstsq(Jw, W @ e, rcond=None)
        gls.append(np.abs(bg) / np.sqrt(np.diag(np.linalg.inv(Jw.T @ Jw))))
    cover_gls = np.mean(np.array(gls) < 3.0)
    cover_ols = np.mean(np.array(ols) < 3.0)
    # measured: 0.99 against 0.77 (3 sd of a correct Gaussian: 0.997)
    assert cover_gls >= 0.95 and cover_ols < 0.85, (cover_gls, cover_ols)


class _Linear:
    """A calibration problem linear in x (the interface of softnav.calibrate.fit._Problem)."""

    def __init__(self, J, y, names):
        self.J, self.y = J, y
        self.layout = type("L", (), {"x_names": names})()

    def _eval(self, x):
        return self.J @ x - self.y, self.J


def test_map_fit_holds_a_parameter_the_data_cannot_separate_and_pulls_to_the_prior():
    """Two columns nearly collinear (r = 0.999 in the data): the one without a prior is held
    at its initial value and reported with its correlation; a registration coordinate with
    a prior of sd 1 between the data's estimate (4) and its mean (0) lands where the
    precisions put it (4 x 1 / (1 + 1) = 2)."""
    from softnav.calibrate.fit import Prior, map_fit
    from softnav.config import Calibrate

    rng = np.random.default_rng(0)
    a = rng.standard_normal(60)
    a[:6] = 0.0
    J = np.column_stack([a, a + 0.03 * rng.standard_normal(60) * (a != 0), np.zeros(60)])
    J[:6, 2] = 1.0 / np.sqrt(6.0)  # the data see x2 alone, with unit precision
    y = J @ np.array([1.0, 1.0, 4.0])  # the data alone: x2 = 4
    prob = _Linear(J, y, ["shear_modulus_mpa", "gain_contrast_1", "rotation_x_deg"])
    prior = Prior(np.array([2]), np.array([0.0]), np.array([1.0]))
    lo, hi = np.full(3, -10.0), np.full(3, 10.0)
    x, _, cov, held, _ = map_fit(prob, np.eye(60), prior, np.zeros(3), lo, hi, Calibrate(), None)
    assert [h[:2] for h in held] == [("gain_contrast_1", "shear_modulus_mpa")]
    assert abs(held[0][2]) > 0.95 and x[1] == 0.0 and cov[1, 1] == 0.0
    assert x[2] == pytest.approx(2.0, rel=1e-6)
    assert cov[2, 2] == pytest.approx(0.5, rel=1e-6)
