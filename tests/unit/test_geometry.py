"""Cavity surfaces, tip frames, trajectories and the sample table."""

import json

import numpy as np
import pytest
import trimesh

from softnav.geometry.cavity import MeshCavity, Sphere
from softnav.geometry.frames import (
    SINGULAR_TOL,
    minimal_rotation,
    paper_grid_pressures,
    pcc_pose_from_pressure,
    tip_frame,
    tip_frames,
)
from softnav.geometry.trajectory import (
    figure_eight,
    helix,
    lemniscate,
    load_csv,
    polyline_on_surface,
    reachable_mask,
    resample_by_arc_length,
)
from softnav.lookup.table import SampleTable, build_targets

CENTER = np.array([0.0, 0.0, 60.0])
RADIUS = 150.0


@pytest.fixture(scope="module")
def sphere():
    return Sphere(CENTER, RADIUS)


@pytest.fixture(scope="module")
def ico():
    """Icosphere (subdivisions 4, 5120 faces) inscribed in the sphere, and its faceting gap."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    mesh.apply_translation(CENTER)
    cavity = MeshCavity(mesh)
    plane_dist = np.abs(np.einsum("ij,ij->i", cavity.face_normals, cavity.triangles[:, 0] - CENTER))
    return cavity, RADIUS - plane_dist.min()


def random_rays(rng, n, spread):
    origins = CENTER + rng.uniform(-spread, spread, (n, 3))
    return origins, rng.normal(size=(n, 3))


# ---------------------------------------------------------------------------------------- sphere


def test_sphere_hits_lie_on_surface_in_front(sphere):
    rng = np.random.default_rng(0)
    o, d = random_rays(rng, 500, 80.0)
    hits = sphere.intersect(o, d)
    assert hits.hit.all()
    assert np.abs(np.linalg.norm(hits.points - CENTER, axis=1) - RADIUS).max() < 1e-6
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(hits.points, o + hits.distance[:, None] * unit, atol=1e-9)
    assert (hits.distance > 0).all()


def test_sphere_from_outside_and_misses(sphere):
    outside = CENTER + np.array([0.0, 0.0, 200.0])
    pts, hit = sphere.first_hit([outside, outside, outside], [[0, 0, -1.0], [0, 0, 1.0], [1.0, 0, 0]])
    np.testing.assert_allclose(pts[0], CENTER + np.array([0, 0, RADIUS]), atol=1e-9)  # near side first
    assert hit.tolist() == [True, False, False]
    assert np.isnan(pts[1:]).all()
    assert not sphere.contains(outside)[0]


def test_sphere_origin_on_surface_takes_far_side(sphere):
    top = CENTER + np.array([0, 0, RADIUS])
    pts, hit = sphere.first_hit(top, [0, 0, -1.0])
    assert hit[0]
    np.testing.assert_allclose(pts[0], CENTER - [0, 0, RADIUS], atol=1e-9)


def test_sphere_closest_point_and_normal(sphere):
    pts = np.array([[10.0, 20.0, 30.0], [0.0, 0.0, 400.0], CENTER])
    cp = sphere.closest_point(pts)
    assert np.abs(np.linalg.norm(cp - CENTER, axis=1) - RADIUS).max() < 1e-9
    np.testing.assert_allclose(cp[1], CENTER + np.array([0, 0, RADIUS]))
    np.testing.assert_allclose(sphere.normal_at(pts)[0], (pts[0] - CENTER) / np.linalg.norm(pts[0] - CENTER))


def test_input_validation(sphere):
    with pytest.raises(ValueError, match="radius_mm"):
        Sphere(CENTER, -1.0)
    with pytest.raises(ValueError, match="center_mm"):
        Sphere([0.0, 1.0], 1.0)
    with pytest.raises(ValueError, match="non-zero"):
        sphere.first_hit(CENTER, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        sphere.contains(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="same length"):
        sphere.first_hit(np.zeros((2, 3)), np.ones((3, 3)))


def test_sphere_describe_and_hash(sphere):
    desc = sphere.describe()
    assert json.loads(json.dumps(desc)) == desc
    assert sphere.sha256() == Sphere(CENTER.copy(), RADIUS).sha256()
    assert sphere.sha256() != Sphere(CENTER, RADIUS + 1e-9).sha256()


# ------------------------------------------------------------------------------------------ mesh


def test_mesh_hits_lie_on_their_triangles(ico):
    cavity, _ = ico
    rng = np.random.default_rng(1)
    o, d = random_rays(rng, 300, 60.0)
    hits = cavity.intersect(o, d)
    assert hits.hit.all()
    tri = cavity.triangles[hits.face]
    offplane = np.einsum("ij,ij->i", hits.points - tri[:, 0], cavity.face_normals[hits.face])
    assert np.abs(offplane).max() < 1e-6
    bary = trimesh.triangles.points_to_barycentric(tri, hits.points)
    assert bary.min() > -1e-6 and bary.max() < 1 + 1e-6
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", hits.points - o, unit) > 0).all()


def test_mesh_first_hit_is_the_nearest_of_all_hits(ico):
    """From outside, a ray through the cavity crosses it twice: the near crossing is reported."""
    cavity, gap = ico
    origin = CENTER + np.array([0.0, 0.0, -400.0])
    pts, hit = cavity.first_hit(origin, [0.01, 0.02, 1.0])
    assert hit[0]
    assert pts[0, 2] < CENTER[2]
    assert abs(np.linalg.norm(pts[0] - CENTER) - RADIUS) <= gap + 1e-9


def test_mesh_agrees_with_sphere_within_faceting(sphere, ico):
    cavity, gap = ico
    rng = np.random.default_rng(2)
    o, d = random_rays(rng, 300, 40.0)
    mesh_hits, sph_hits = cavity.intersect(o, d), sphere.intersect(o, d)
    radial = np.linalg.norm(mesh_hits.points - CENTER, axis=1)
    assert (radial <= RADIUS + 1e-9).all() and (radial >= RADIUS - gap - 1e-9).all()
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    cos_inc = np.einsum("ij,ij->i", sph_hits.normal, unit)
    sep = np.linalg.norm(mesh_hits.points - sph_hits.points, axis=1)
    assert (sep <= gap / cos_inc * 1.01 + 1e-9).all()
    assert np.degrees(np.arccos(np.einsum("ij,ij->i", mesh_hits.normal, sph_hits.normal).clip(-1, 1))).max() < 5.0


def test_mesh_against_trimesh_ray_when_rtree_present(ico):
    pytest.importorskip("rtree")
    from trimesh.ray.ray_triangle import RayMeshIntersector

    cavity, _ = ico
    rng = np.random.default_rng(3)
    o, d = random_rays(rng, 100, 60.0)
    loc, ray, _ = RayMeshIntersector(cavity.mesh).intersects_location(o, d, multiple_hits=False)
    ours = cavity.first_hit(o, d)[0]
    np.testing.assert_allclose(ours[ray], loc, atol=1e-6)


def test_mesh_contains_and_closest_point(sphere, ico):
    cavity, gap = ico
    rng = np.random.default_rng(4)
    pts = CENTER + rng.uniform(-1.3 * RADIUS, 1.3 * RADIUS, (200, 3))
    radial = np.linalg.norm(pts - CENTER, axis=1)
    clear = np.abs(radial - RADIUS) > gap + 1e-6
    np.testing.assert_array_equal(cavity.contains(pts)[clear], sphere.contains(pts)[clear])
    cp = cavity.closest_point(pts[:20])
    assert (np.abs(np.linalg.norm(cp - CENTER, axis=1) - RADIUS) <= gap + 1e-9).all()
    # independent check: trimesh's pairwise point-triangle kernel, minimised over all faces
    tri = cavity.triangles
    for x, c in zip(pts[:5], cp[:5]):
        ref = trimesh.triangles.closest_point(tri, np.repeat(x[None], len(tri), axis=0))
        best = ref[np.argmin(np.linalg.norm(ref - x, axis=1))]
        assert abs(np.linalg.norm(best - x) - np.linalg.norm(c - x)) < 1e-6


def test_mesh_validation_file_and_hash(tmp_path, ico):
    cavity, _ = ico
    broken = cavity.mesh.copy()
    broken.update_faces(np.arange(len(broken.faces)) > 0)
    with pytest.raises(ValueError, match="watertight"):
        MeshCavity(broken)
    with pytest.raises(ValueError, match="not found"):
        MeshCavity.from_file(tmp_path / "missing.stl")
    small = trimesh.creation.icosphere(subdivisions=1, radius=10.0)
    path = tmp_path / "cavity.stl"
    small.export(path)
    loaded = MeshCavity.from_file(path)
    assert loaded.sha256() == MeshCavity.from_file(path).sha256()
    assert json.loads(json.dumps(loaded.describe()))["n_faces"] == len(small.faces)
    moved = small.copy()
    moved.apply_translation([1e-6, 0, 0])
    assert MeshCavity(moved).sha256() != MeshCavity(small).sha256()
    inverted = small.copy()
    inverted.invert()
    assert MeshCavity(inverted).contains([0.0, 0.0, 0.0])[0]


# ---------------------------------------------------------------------------------------- frames


def test_frame_is_rotation_with_axis_as_z():
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(200, 3))
    axes[:, 2] = np.abs(axes[:, 2]) - 0.5
    rot, singular = tip_frames(axes)
    assert not singular.any()
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(rot[:, :, 2], axes / np.linalg.norm(axes, axis=1, keepdims=True), atol=1e-15)
    np.testing.assert_allclose(tip_frame([0, 0, 1.0]), np.eye(3))
    np.testing.assert_allclose(minimal_rotation(np.array([0, 0, 1.0]), axes[0]), rot[0], atol=1e-12)


def _axis(tilt_deg, azimuth_deg):
    t, a = np.broadcast_arrays(np.deg2rad(tilt_deg), np.deg2rad(azimuth_deg))
    return np.column_stack([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


@pytest.mark.parametrize(
    "axes",
    [
        _axis(np.linspace(-30, 30, 601), 0.0),  # tilting through the straight pose in the x-z plane
        _axis(np.linspace(-30, 30, 601), 60.0),
        _axis(0.5, np.linspace(0, 720, 1441)),  # circling at small tilt
        _axis(1e-4, np.linspace(0, 360, 721)),
    ],
)
def test_frame_is_continuous_through_straight_pose(axes):
    rot, _ = tip_frames(axes)
    frame_step = np.linalg.norm(np.diff(rot, axis=0), axis=(1, 2))
    axis_step = np.linalg.norm(np.diff(axes, axis=0), axis=1)
    assert (frame_step <= 2.0 * axis_step + 1e-12).all()  # O(step): no flips


@pytest.mark.filterwarnings("error")  # the NaN frame at -e_z is set quietly, without RuntimeWarnings
def test_frame_singularity_flagged():
    near = np.array([1e-7, 0.0, -1.0])
    rot, singular = tip_frames(np.array([near, [0.0, 2e-6, -1.0], [0.0, 0.0, 1.0]]))
    assert singular.tolist() == [True, False, False]
    assert np.isnan(rot[0]).all()
    rot, singular = tip_frames(np.array([[0.0, 0.0, -1.0]]))  # exactly -e_z: 1 / (1 + c) = inf
    assert singular[0] and np.isnan(rot[0]).all()
    with pytest.raises(ValueError, match="singular"):
        tip_frame(near)
    assert SINGULAR_TOL == 1e-6


# ---------------------------------------------------------------------------------- trajectories


def test_figure_eight_on_surface_and_sized():
    centred = Sphere(np.zeros(3), RADIUS)
    pts = figure_eight(centred, [0.0, 0.0, 1.0], size_deg=40.0, n_points=400, loops=2)
    assert pts.shape == (800, 3)
    assert np.abs(np.linalg.norm(pts, axis=1) - RADIUS).max() < 1e-6
    np.testing.assert_allclose(pts[0], [0, 0, RADIUS], atol=1e-9)  # starts at the centre
    np.testing.assert_allclose(pts[:400], pts[400:], atol=1e-9)  # loops repeat
    # tangent plane is perpendicular to the view: the extreme points subtend exactly size_deg
    lat = np.degrees(np.arctan2(pts[:, 0], pts[:, 2]))
    assert abs(lat.max() - lat.min() - 40.0) < 1e-6
    height = np.degrees(np.arctan2(pts[:, 1], pts[:, 2])).max()  # Gerono: y = (a / 2) sin 2t
    assert abs(height - np.degrees(np.arctan(np.tan(np.radians(20.0)) / 2.0))) < 1e-6


def test_figure_eight_size_mm_and_offcentre(sphere):
    pts = figure_eight(sphere, [0.3, 0.0, 1.0], size_mm=60.0, n_points=100, kind="bernoulli")
    assert np.abs(np.linalg.norm(pts - CENTER, axis=1) - RADIUS).max() < 1e-6
    with pytest.raises(ValueError, match="exactly one"):
        figure_eight(sphere, [0, 0, 1.0], size_deg=10.0, size_mm=10.0)
    with pytest.raises(ValueError, match="kind"):
        lemniscate("spiral", 1.0, 10)


def test_helix_polar_angle_is_linear():
    centred = Sphere(np.zeros(3), RADIUS)
    pts = helix(centred, [0, 0, 1.0], 5.0, 35.0, 3.0, 301)
    polar = np.degrees(np.arccos(pts[:, 2] / RADIUS))
    np.testing.assert_allclose(polar, np.linspace(5.0, 35.0, 301), atol=1e-6)


def test_resample_by_arc_length_on_circle_and_line():
    r, spacing = 50.0, 5.0
    theta = np.linspace(0.0, np.pi, 20001)
    arc = np.column_stack([r * np.cos(theta), r * np.sin(theta), np.zeros_like(theta)])
    out = resample_by_arc_length(arc, spacing)
    angles = np.arctan2(out[:, 1], out[:, 0])
    k = np.arange(out.shape[0] - 1)
    np.testing.assert_allclose(angles[:-1], k * spacing / r, atol=1e-6)
    np.testing.assert_allclose(out[-1], arc[-1])
    line = np.array([[0, 0, 0], [0, 0, 0], [10.0, 0, 0], [10.0, 5.0, 0]])
    out = resample_by_arc_length(line, 4.0)
    np.testing.assert_allclose(out[:, :2], [[0, 0], [4, 0], [8, 0], [10, 2], [10, 5]])


def test_load_csv_and_polyline(tmp_path, sphere):
    path = tmp_path / "path.csv"
    path.write_text("x,y,z\n0,0,100\n50,0,100\n50,50,100\n")
    pts = load_csv(path)
    assert pts.shape == (3, 3)
    path.write_text("0,0,100\n50,0,100\n")
    assert load_csv(path).shape == (2, 3)
    on_s = polyline_on_surface(pts, sphere, spacing_mm=2.0)
    assert np.abs(np.linalg.norm(on_s - CENTER, axis=1) - RADIUS).max() < 1e-6
    steps = np.linalg.norm(np.diff(on_s, axis=0), axis=1)
    # arc-length spacing: every chord is at most the spacing, and equal to it except the
    # one chord that cuts the polyline's corner (and the remainder at the end)
    assert steps.max() < 2.0 + 0.05
    assert (np.abs(steps[:-1] - 2.0) > 0.05).sum() <= 1
    path.write_text("1,2\n")
    with pytest.raises(ValueError, match="expected 3"):
        load_csv(path)


# ---------------------------------------------------------------------------------------- table


def small_table(sphere, with_sens=False):
    u = paper_grid_pressures(7, 60.0)
    pos, axis = pcc_pose_from_pressure(u)
    sens = {"dpos_du": np.zeros((len(u), 3, 3)), "daxis_du": np.zeros((len(u), 3, 3))} if with_sens else {}
    return SampleTable.from_sweep(u, pos, axis, sphere, **sens)


def test_build_targets_and_table(sphere):
    table = small_table(sphere)
    assert table.n_samples == 3 * 49 and table.n_chambers == 3 and table.hit.all()
    assert np.abs(np.linalg.norm(table.target_point_mm - CENTER, axis=1) - RADIUS).max() < 1e-6
    assert table.target_tree.n == table.n_samples
    with pytest.raises(ValueError):
        table.pressure_kpa[0, 0] = 1.0  # read-only
    center, radius = table.target_bounds
    assert (np.linalg.norm(table.valid_targets - center, axis=1) <= radius + 1e-9).all()
    _coarse, _coverage = table.coarse_targets
    d_true = np.linalg.norm(table.valid_targets - [0.0, 0.0, 50.0], axis=1).min()
    assert table.target_distance_lower_bound(np.array([0.0, 0.0, 50.0])) <= d_true


def test_build_targets_flags_tips_outside(sphere):
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 500.0]])
    targets, hit, inside = build_targets(pos, [[0, 0, 1.0], [0, 0, -1.0]], sphere)
    assert inside.tolist() == [True, False] and hit.tolist() == [True, False]
    assert np.isnan(targets[1]).all()


def test_table_validation(sphere):
    table = small_table(sphere)
    args = dict(
        pressure_kpa=table.pressure_kpa,
        tip_position_mm=table.tip_position_mm,
        tip_axis=table.tip_axis,
        target_point_mm=table.target_point_mm,
        hit=table.hit,
    )
    with pytest.raises(ValueError, match="tip_position_mm must have shape"):
        SampleTable(**{**args, "tip_position_mm": table.tip_position_mm[:-1]})
    with pytest.raises(ValueError, match="unit"):
        SampleTable(**{**args, "tip_axis": 2.0 * table.tip_axis})
    with pytest.raises(ValueError, match="together"):
        SampleTable(**args, dpos_du=np.zeros((table.n_samples, 3, 3)))
    with pytest.raises(ValueError, match="dpos_du must have shape"):
        SampleTable(**args, dpos_du=np.zeros((table.n_samples, 3, 2)), daxis_du=np.zeros((table.n_samples, 3, 2)))
    bad = table.target_point_mm.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="finite where hit"):
        SampleTable(**{**args, "target_point_mm": bad})
    assert small_table(sphere, with_sens=True).has_sensitivities


def test_reachable_mask(sphere):
    table = small_table(sphere)
    far = CENTER + np.array([0.0, 0.0, -RADIUS])
    mask = reachable_mask(np.vstack([table.valid_targets[:3], far]), table, tol_mm=1.0)
    assert mask.tolist() == [True, True, True, False]
    assert reachable_mask(far, table.valid_targets, tol_mm=1e4).tolist() == [True]
