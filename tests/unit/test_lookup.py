"""The lookup stage: sweep.h5 + cavity -> lookup.h5 (targeting points, flags, hashes), and its CLI."""

import json

import h5py
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import Cavity as CavityCfg
from softnav.errors import InputError
from softnav.geometry.cavity import MeshCavity, Sphere, cavity_from_config
from softnav.hashing import content_hash
from softnav.io import schema
from softnav.lookup import targets as lookup_targets
from softnav.lookup.table import SampleTable
from softnav.plant.synthetic import pcc_sweep_data
from softnav.stages import LOOKUP
from softnav.stages.base import RunContext

U_MAX = 55.0
LENGTH = 120.0
CENTER = (0.0, 0.0, 100.0)


def synthetic_sweep(n_per_axis=5, length_mm=LENGTH):
    """SweepData of the PCC model over the paper grid, every SWEEP_FIELD filled."""
    data = pcc_sweep_data(U_MAX, n_per_axis, config_sha256="x", length_mm=length_mm)
    data.attrs["mesh_sha256"] = "y"
    return data


def write_config(path, cavity_yaml):
    path.write_text(
        "name: t\n"
        "robot:\n"
        "  geometry: {n_chambers: 3, chamber_inner_radius_mm: 2.0, chamber_outer_radius_mm: 4.0,\n"
        "             pitch_radius_mm: 5.5, outer_radius_mm: 11.0, length_mm: 120.0, tip_cap_mm: 6.0}\n"
        "  material: {shear_modulus_mpa: 0.038, bulk_modulus_mpa: 19.0}\n"
        f"  u_max_kpa: {U_MAX}\n"
        f"cavity: {cavity_yaml}\n"
    )
    return path


@pytest.fixture()
def sweep_file(tmp_path):
    data = synthetic_sweep()
    conv = data.samples["converged"]
    conv[3] = False  # one failed FEM case, its pose garbage
    data.samples["tip_position_mm"][3] = np.nan
    data.samples["tip_axis"][3] = np.nan
    path = tmp_path / "sweep.h5"
    schema.write_sweep(path, data)
    return path, data


def test_lookup_resamples_the_interpolant_at_its_own_density(tmp_path, ci_config):
    """lookup.points_per_axis: a 9 x 9 sweep of the constant-curvature robot gives 13 x 13
    targets per face (any density: the paper's 31 the same way) from its Hermite interpolant,
    within the interpolant's error of the exact map (0.010 mm on 6.9 kPa steps, 120 mm
    arm; bilinear: 0.54 mm); /nodes keeps the sweep's samples, and the table's interpolant is
    built from them (the same pose at any pressure)."""
    from softnav.config import Lookup
    from softnav.geometry.frames import pcc_pose_from_pressure
    from softnav.lookup.interp import PoseMap

    data = synthetic_sweep(9)
    path = tmp_path / "sweep.h5"
    schema.write_sweep(path, data)
    cfg = ci_config.model_copy(
        update={"cavity": CavityCfg(diameter_mm=300.0, center_mm=CENTER), "lookup": Lookup(points_per_axis=13)}
    )
    info = LOOKUP.run(cfg, {"sweep": path}, tmp_path / "lookup.h5", RunContext())
    assert info.samples == 1 + 3 * 12 + 3 * 12**2  # the unique vectors of 3 faces of 13 x 13
    lk = schema.read_lookup(tmp_path / "lookup.h5")
    s = lk.samples
    assert s["derived"].all() and s["converged"].all()
    pos, axis = pcc_pose_from_pressure(s["pressure_kpa"], length_mm=LENGTH)
    assert np.linalg.norm(s["tip_position_mm"] - pos, axis=1).max() < 0.03
    assert np.degrees(np.arccos(np.clip(np.sum(s["tip_axis"] * axis, axis=1), -1, 1))).max() < 0.03
    np.testing.assert_array_equal(lk.nodes["pressure_kpa"], data.samples["pressure_kpa"])
    table = SampleTable.from_lookup(lk)
    u = np.array([12.3, 40.1, 3.3])
    np.testing.assert_allclose(table.pose_map.evaluate(u).position_mm, PoseMap(data.samples).tip_pose(u)[0], atol=1e-12)


def test_run_writes_targets_on_s_and_flags(tmp_path, sweep_file, ci_config):
    path, data = sweep_file
    cfg = ci_config.model_copy(update={"cavity": CavityCfg(diameter_mm=300.0, center_mm=CENTER)})
    out = tmp_path / "lookup.h5"
    info = LOOKUP.run(cfg, {"sweep": path}, out, RunContext())
    m = data.n_samples
    assert info.samples == m and info.not_converged == 1
    assert info.hits + info.misses + info.outside + info.not_converged == m
    lk = schema.read_lookup(out)
    s = lk.samples
    assert not s["hit"][3] and not s["inside"][3] and np.isnan(s["target_point_mm"][3]).all()
    hit = s["hit"]
    assert hit.sum() == m - 1  # every converged PCC tip is inside the 300 mm sphere and points at it
    radial = np.linalg.norm(s["target_point_mm"][hit] - CENTER, axis=1)
    assert np.abs(radial - 150.0).max() < 1e-6
    # s = p + t n with t > 0: the targets lie on the tip axes, in front of the tips
    t = s["target_distance_mm"][hit]
    np.testing.assert_allclose(
        s["target_point_mm"][hit], s["tip_position_mm"][hit] + t[:, None] * s["tip_axis"][hit], atol=1e-9
    )
    assert (t > 0).all()
    for name in lookup_targets.CARRIED:
        np.testing.assert_array_equal(s[name][hit], data.samples[name][hit])
    a = lk.attrs
    assert a["kind"] == "lookup" and a["schema_version"] == schema.SCHEMA_VERSION
    c = cfg.calibrate
    assert a["config_sha256"] == content_hash(
        {
            "cavity": content_hash(cfg.cavity),
            "lookup": content_hash(cfg.lookup),
            "calibrate.registration_rotation_deg": content_hash(c.registration_rotation_deg),
            "calibrate.registration_translation_mm": content_hash(c.registration_translation_mm),
        }
    )
    assert a["sweep_config_sha256"] == "x" and a["sweep_mesh_sha256"] == "y"
    assert a["cavity_sha256"] == Sphere(np.array(CENTER), 150.0).sha256()
    assert lk.cavity == {"type": "sphere", "center_mm": list(CENTER), "radius_mm": 150.0}
    assert not any(p.name.startswith(".lookup.h5.tmp") for p in tmp_path.iterdir())
    table = SampleTable.from_lookup(out)
    assert table.n_samples == m - 1 and table.has_sensitivities and table.hit.all()


def test_outputs_are_reproducible(tmp_path, sweep_file, ci_config):
    path, _ = sweep_file
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    LOOKUP.run(ci_config, {"sweep": path}, a, RunContext())
    LOOKUP.run(ci_config, {"sweep": path}, b, RunContext())
    la, lb = schema.read_lookup(a), schema.read_lookup(b)
    assert la.attrs == lb.attrs
    for name in schema.LOOKUP_FIELDS:
        np.testing.assert_array_equal(la.samples[name], lb.samples[name])


def test_misses_and_tips_outside_are_flagged(tmp_path, ci_config):
    """A small sphere around the base: long robots poke out, short-ish ones point out of a cap."""
    data = synthetic_sweep(n_per_axis=5)
    path = tmp_path / "sweep.h5"
    schema.write_sweep(path, data)
    cfg = ci_config.model_copy(update={"cavity": CavityCfg(diameter_mm=230.0, center_mm=(0.0, 0.0, 0.0))})
    info = LOOKUP.run(cfg, {"sweep": path}, tmp_path / "lookup.h5", RunContext())
    lk = schema.read_lookup(tmp_path / "lookup.h5")
    r = np.linalg.norm(data.samples["tip_position_mm"], axis=1)
    np.testing.assert_array_equal(lk.samples["inside"], r <= 115.0)
    assert info.outside == int((r > 115.0).sum()) > 0
    assert info.misses == 0  # from inside a closed sphere every ray hits
    # a tip outside S pointing away: hit False even though the ray may meet nothing
    assert not lk.samples["hit"][r > 115.0].any()


def test_mesh_cavity_relative_to_config_and_cli(tmp_path, sweep_file):
    path, data = sweep_file
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=150.0)
    mesh.apply_translation(CENTER)
    (tmp_path / "geo").mkdir()
    mesh.export(tmp_path / "geo" / "cavity.stl")
    cfg_file = write_config(tmp_path / "cfg.yaml", "{shape: mesh, mesh_file: geo/cavity.stl}")
    out = tmp_path / "out" / "lookup.h5"
    res = CliRunner().invoke(app, ["lookup", str(cfg_file), "--sweep", str(path), "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert f"{data.n_samples} samples, {data.n_samples - 1} hits, 0 misses, 0 outside, 1 not converged" in res.output
    lk = schema.read_lookup(out)
    cavity = MeshCavity.from_file(tmp_path / "geo" / "cavity.stl")  # STL stores float32 vertices
    hit = lk.samples["hit"]
    targets = lk.samples["target_point_mm"][hit]
    assert np.linalg.norm(cavity.closest_point(targets) - targets, axis=1).max() < 1e-6  # on S
    assert lk.attrs["cavity_sha256"] == cavity.sha256()
    assert json.loads(lk.attrs["cavity_json"])["type"] == "mesh"


def test_bad_inputs_exit_2_with_one_line(tmp_path, sweep_file):
    path, _ = sweep_file
    runner = CliRunner()
    out = tmp_path / "l.h5"

    def lookup(cfg, sweep):
        return runner.invoke(app, ["lookup", str(cfg), "--sweep", str(sweep), "-o", str(out)])

    cfg_file = write_config(tmp_path / "cfg.yaml", "{shape: sphere}")
    res = lookup(cfg_file, tmp_path / "nope.h5")
    assert res.exit_code == 2 and "nope.h5" in res.output and "no such file" in res.output
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["kind"] = "mesh"
    res = lookup(cfg_file, tmp_path / "other.h5")
    assert res.exit_code == 2 and "expected a softnav 'sweep' file" in res.output
    (tmp_path / "bad.stl").write_text("solid garbage\n this is not an stl\n")
    res = lookup(write_config(tmp_path / "cfg2.yaml", "{shape: mesh, mesh_file: bad.stl}"), path)
    assert res.exit_code == 2 and "cavity.mesh_file" in res.output and "bad.stl" in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = lookup(write_config(tmp_path / "cfg3.yaml", "{shape: mesh, mesh_file: missing.stl}"), path)
    assert res.exit_code == 2 and "missing.stl" in res.output and "no such file" in res.output
    assert not out.exists()


def test_read_lookup_rejects_wrong_kind_and_damage(tmp_path, sweep_file, ci_config):
    path, _ = sweep_file
    with pytest.raises(InputError, match="expected a softnav 'lookup' file"):
        schema.read_lookup(path)
    out = tmp_path / "lookup.h5"
    LOOKUP.run(ci_config, {"sweep": path}, out, RunContext())
    with h5py.File(out, "a") as f:
        del f["lookup/hit"]
    with pytest.raises(InputError, match=r"lookup\.h5.*incomplete"):
        schema.read_lookup(out)


def test_load_checks_the_cavity(tmp_path, sweep_file, ci_config):
    path, _ = sweep_file
    out = tmp_path / "lookup.h5"
    LOOKUP.run(ci_config, {"sweep": path}, out, RunContext())
    cavity = cavity_from_config(ci_config.cavity)
    table = lookup_targets.load_table(out, cavity)
    assert isinstance(cavity, Sphere) and table.n_samples > 0
    other = cavity_from_config(CavityCfg(diameter_mm=299.0))
    with pytest.raises(InputError, match="different cavity"):
        lookup_targets.load_table(out, other)


def test_cavity_from_config():
    sph = cavity_from_config(CavityCfg(diameter_mm=200.0, center_mm=(1.0, 2.0, 3.0)))
    assert sph.radius_mm == 100.0 and sph.center_mm.tolist() == [1.0, 2.0, 3.0]


def test_compute_targets_flags_a_missing_ray():
    """Closed surfaces are always hit from inside; an open one (faked here) may be missed."""

    class HalfSphere:  # the upper half of the 300 mm sphere only
        def __init__(self):
            self.sphere = Sphere(np.array(CENTER), 150.0)

        def intersect(self, o, d):
            hits = self.sphere.intersect(o, d)
            keep = hits.hit & (hits.points[:, 2] > CENTER[2])
            pts = np.where(keep[:, None], hits.points, np.nan)
            return type(hits)(pts, keep, np.where(keep, hits.distance, np.nan), hits.normal, hits.face)

        def contains(self, p):
            return self.sphere.contains(p)

    samples = {
        "tip_position_mm": np.array([[0.0, 0.0, 100.0], [0.0, 0.0, 100.0], [0.0, 0.0, 400.0]]),
        "tip_axis": np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0]]),
        "converged": np.array([True, True, True]),
    }
    flags = lookup_targets.compute_targets(samples, HalfSphere())
    assert flags["hit"].tolist() == [True, False, False]
    assert flags["inside"].tolist() == [True, True, False]
    assert lookup_targets.summarise(flags, samples["converged"]) == {
        "samples": 3,
        "hits": 1,
        "misses": 1,
        "outside": 1,
        "not_converged": 0,
    }


def test_a_calibrated_registration_casts_the_model_in_the_tracker_frame(tmp_path, sweep_file, ci_config):
    """With calibrate.registration_* set (a calibrated.yaml), lookup carries each sample
    into the tracker frame (x -> R x + t, a -> R a) before casting it onto the cavity,
    which is known in that frame; checked against a rotation built here (scipy)."""
    from scipy.spatial.transform import Rotation

    path, data = sweep_file
    rot, trans = (0.9, -0.4, 1.3), (1.5, -2.0, 0.7)
    cfg = ci_config.model_copy(
        update={
            "cavity": CavityCfg(diameter_mm=300.0, center_mm=CENTER),
            "calibrate": ci_config.calibrate.model_copy(
                update={"registration_rotation_deg": rot, "registration_translation_mm": trans}
            ),
        }
    )
    LOOKUP.run(cfg, {"sweep": path}, tmp_path / "lookup.h5", RunContext())
    s = schema.read_lookup(tmp_path / "lookup.h5").samples
    R = Rotation.from_rotvec(rot, degrees=True).as_matrix()
    ok = s["converged"].astype(bool)
    x = data.samples["tip_position_mm"][ok] @ R.T + np.array(trans)
    a = data.samples["tip_axis"][ok] @ R.T
    np.testing.assert_allclose(s["tip_position_mm"][ok], x, atol=1e-9)
    np.testing.assert_allclose(s["tip_axis"][ok], a, atol=1e-12)
    np.testing.assert_allclose(s["dpos_du"][ok], np.einsum("ij,mjn->min", R, data.samples["dpos_du"][ok]), atol=1e-12)
    hit = s["hit"]
    radial = np.linalg.norm(s["target_point_mm"][hit] - CENTER, axis=1)
    assert hit.sum() > 0 and np.abs(radial - 150.0).max() < 1e-6
    t = s["target_distance_mm"][hit]
    np.testing.assert_allclose(
        s["target_point_mm"][hit], s["tip_position_mm"][hit] + t[:, None] * s["tip_axis"][hit], atol=1e-9
    )


def test_a_mesh_cavity_must_hold_the_robot_at_rest(tmp_path, sweep_file):
    """The robot of write_config at rest (r = 11 mm, 0 <= z <= 120 mm) has its farthest point
    from (0, 0, 100) on the base rim, sqrt(11^2 + 100^2) = 100.6 mm away: an icosphere of
    radius 101 (its facets a little inside) leaves no room, one of 103 about 2 mm, above the
    1 mm clearance."""
    path, _ = sweep_file
    out = tmp_path / "out" / "lookup.h5"
    for radius, code in ((101.0, 2), (103.0, 0)):
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
        mesh.apply_translation(CENTER)
        mesh.export(tmp_path / f"c{radius:g}.stl")
        cfg = write_config(tmp_path / f"c{radius:g}.yaml", f"{{shape: mesh, mesh_file: c{radius:g}.stl}}")
        res = CliRunner().invoke(app, ["lookup", str(cfg), "--sweep", str(path), "-o", str(out)])
        assert res.exit_code == code, res.output
        if code == 2:
            line = res.output.strip()
            assert "\n" not in line and "cavity.mesh_file = 'c101.stl': does not hold robot at rest" in line
            assert not out.parent.exists()


def test_rest_clearance_of_a_sphere_is_its_closed_form():
    """Sampled clearance on a Sphere against r - |farthest rim point - c| (the rim points
    facing away from the centre are samples, so the two agree to rounding)."""
    from softnav.geometry.cavity import rest_clearance_mm

    inside = rest_clearance_mm(Sphere(np.array([0.0, 0.0, 100.0]), 150.0), 60.0, 11.0)
    assert inside == pytest.approx(150.0 - np.hypot(11.0, 100.0), abs=1e-9)  # base rim, 49.397 mm
    outside = rest_clearance_mm(Sphere(np.array([0.0, 0.0, 30.0]), 20.0), 60.0, 11.0)
    assert outside == pytest.approx(20.0 - np.hypot(11.0, 30.0), abs=1e-9)  # both rims 11.95 mm out
