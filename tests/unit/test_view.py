"""softnav view: camera projection, FOV footprint, the body interpolation, frames, videos, ParaView.

The references are computed by hand: a camera on +z sees ``p + (a, b, c)`` at ``(a/c, b/c)``;
a cone of half-angle alpha projects to the circle ``tan(alpha)``; a camera at the sphere's
centre sees the wall head-on at the radius; a sweep whose displacements are linear in the
pressures (``d(u) = sum_c u_c f_c``, with ``f_c`` the chamber-0 field rotated to chamber c)
is interpolated exactly by the bilinear rule, on every sector.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from softnav.geometry.cavity import Sphere, cavity_from_config
from softnav.io import schema
from softnav.mesh.build import build_mesh
from softnav.plant.synthetic import pcc_sweep_data
from softnav.sweep.grid import rotation_z
from softnav.view.render import Renderer, ViewSettings, empty_frame, frame_steps, frame_times, write_png, write_video
from softnav.view.scene import ArcBody, Shot, SweepBody, boundary_quads, cast_image, fov_footprint
from softnav.view.status import LEVEL_COLOURS, RunState, is_simulated, log_state, run_state

SMALL = ViewSettings(width_px=640, height_px=360, camera_pixels=48)


def test_camera_projects_a_known_point_and_the_fov_cone():
    shot = Shot.from_pose([1.0, 2.0, 60.0], [0.0, 0.0, 1.0])  # frame = identity
    np.testing.assert_allclose(shot.project(np.array([[1.0 + 10, 2.0 - 5, 160.0]])), [[0.1, -0.05]], atol=1e-12)
    assert np.all(np.isnan(shot.project(np.array([[0.0, 0.0, 10.0]]))))  # behind the camera
    # a tilted camera: the point on its axis projects to the origin, x_L / y_L offsets to (s/d, 0) / (0, s/d)
    axis = np.array([math.sin(0.4), 0.0, math.cos(0.4)])
    shot = Shot.from_pose([0.0, 0.0, 50.0], axis)
    x_l, y_l = shot.rotation[:, 0], shot.rotation[:, 1]
    p = shot.origin + 100.0 * axis
    np.testing.assert_allclose(
        shot.project(np.stack([p, p + 7.0 * x_l, p + 7.0 * y_l])), [[0, 0], [0.07, 0], [0, 0.07]], atol=1e-12
    )
    sphere = Sphere(np.array([0.0, 0.0, 100.0]), 150.0)
    ring = fov_footprint(sphere, shot, 20.0)
    assert np.allclose(np.linalg.norm(ring - sphere.center_mm, axis=1), 150.0)  # on S
    np.testing.assert_allclose(np.linalg.norm(shot.project(ring), axis=1), math.tan(math.radians(20.0)), rtol=1e-9)


def test_cast_image_from_the_centre_sees_the_wall_head_on():
    sphere = Sphere(np.array([0.0, 0.0, 100.0]), 150.0)
    shot = Shot.from_pose(sphere.center_mm, [0.0, 0.0, 1.0])
    img = cast_image(sphere, shot, 0.5, 32, 10.0)
    tissue = np.array([0.93, 0.62, 0.55])
    # normal incidence at 150 mm: brightness 1 on even checker cells, 0.78 on odd ones
    ratio = img[..., 0] / tissue[0]
    assert set(np.round(np.unique(ratio), 6)) == {0.78, 1.0}
    np.testing.assert_allclose(img / tissue, np.repeat(ratio[..., None], 3, axis=2), atol=1e-12)
    # outside a closed surface every ray misses: black
    away = Shot.from_pose([0.0, 0.0, 400.0], [0.0, 0.0, 1.0])
    assert np.all(cast_image(sphere, away, 0.5, 8, 10.0) == 0)


def _linear_sweep(robot, n_per_axis=5):
    """A sweep whose displacements are d(u) = sum_c u_c f_c (exact for the bilinear rule)."""
    mesh = build_mesh(robot)
    data = pcc_sweep_data(robot.u_max_kpa, n_per_axis)
    x = mesh.points
    f0 = np.stack([0.02 * x[:, 2] + 0.01 * x[:, 0], 0.005 * x[:, 1], 0.001 * x[:, 2] ** 1.2], axis=1)

    def field(c):  # f_c(x) = R_c f0(R_c^-1 x)
        R = rotation_z(2 * math.pi * c / 3)
        xr = x @ R  # R^-1 x for each row
        f = np.stack([0.02 * xr[:, 2] + 0.01 * xr[:, 0], 0.005 * xr[:, 1], 0.001 * np.abs(xr[:, 2]) ** 1.2], 1)
        return f @ R.T

    fields = np.stack([field(c) for c in range(3)])
    np.testing.assert_allclose(fields[0], f0, atol=1e-12)
    solved = ~data.samples["derived"]
    p = data.samples["pressure_kpa"][solved]
    data.displacement_mm = np.einsum("mc,cnk->mnk", p, fields).astype("f4")
    data.attrs["mesh_sha256"] = schema.mesh_sha256(mesh)
    return mesh, data, fields


def test_sweep_body_interpolates_linear_fields_exactly_on_every_sector(ci_config):
    mesh, data, fields = _linear_sweep(ci_config.robot)
    body = SweepBody(mesh, data.samples, data.displacement_mm, data.attrs)
    rng = np.random.default_rng(3)
    for _ in range(12):
        u = rng.uniform(0, 55.0, 3)
        u[rng.integers(3)] = 0.0  # on a sector plane: no common mode
        want = np.einsum("c,cnk->nk", u, fields)
        np.testing.assert_allclose(body.displacement(u), want, atol=2e-5 * np.abs(want).max())  # f4 storage
    # the common mode is neglected: u and u - min(u) give the same body
    u = np.array([30.0, 12.0, 20.0])
    np.testing.assert_allclose(body.displacement(u), body.displacement(u - 12.0), atol=0)
    assert len(boundary_quads(mesh.hexes)) < 6 * len(mesh.hexes)
    # a symmetric sweep with a common-mode layer (sweep.common_levels): the layer's rows lie
    # on no sector plane and are not drawn from, nor do they make it look per-sector
    levels = np.unique(data.samples["pressure_kpa"][:, 0])
    a, b = np.meshgrid(levels, levels, indexing="ij")
    face = np.column_stack([a.ravel(), b.ravel(), np.zeros(a.size)])
    P = np.concatenate([face, face + 10.0])
    disp = np.einsum("mc,cnk->mnk", P, fields)
    disp[len(face) :] = 1e3
    layered = SweepBody(mesh, {"pressure_kpa": P, "rotation_steps": np.zeros(len(P), int)}, disp, {})
    assert not layered.per_sector
    for _ in range(6):
        u = rng.uniform(0, 55.0, 3)
        u[rng.integers(3)] = 0.0
        want = np.einsum("c,cnk->nk", u, fields)
        np.testing.assert_allclose(layered.displacement(u), want, atol=1e-9 * np.abs(want).max())


def test_sweep_body_of_a_sweep_without_symmetry_copies_and_in_the_tracker_frame(ci_config):
    """Every sector solved (a calibrated model's sweep): each sector's rows fill its own grid,
    so fields that are *not* rotation copies of each other (here three unrelated linear
    fields, d(u) = sum_c u_c g_c) are still interpolated exactly; with a registration the
    body is drawn at R (X + d) + t."""
    from softnav.calibrate.rigid import rotation

    mesh, data, _ = _linear_sweep(ci_config.robot)
    rng = np.random.default_rng(5)
    g = rng.normal(size=(3, len(mesh.points), 3)) * np.array([0.3, 0.2, 0.1])
    levels = np.unique(data.samples["pressure_kpa"][:, 0])
    a, b = np.meshgrid(levels, levels, indexing="ij")
    blocks = []
    for z in range(3):  # the three sectors' (a, b) grids: chamber z at 0
        B = np.zeros((a.size, 3))
        B[:, (z + 1) % 3], B[:, (z + 2) % 3] = a.ravel(), b.ravel()
        blocks.append(B)
    layer = np.column_stack([a.ravel(), b.ravel(), np.zeros(a.size)]) + 10.0  # a common-mode layer
    P = np.concatenate([*blocks, layer])
    samples = {"pressure_kpa": P, "rotation_steps": np.zeros(len(P), int)}
    disp = np.einsum("mc,cnk->mnk", P, g)
    disp[-len(layer) :] = 1e3  # a layer row drawn from would show at once
    R, t = rotation(np.radians([2.0, -1.0, 30.0])), np.array([5.0, -3.0, 40.0])
    body = SweepBody(mesh, samples, disp, {"grid_levels_kpa": levels}, frame=(R, t))
    assert body.per_sector
    for _ in range(12):
        u = rng.uniform(0, 55.0, 3)
        u[rng.integers(3)] = 0.0
        want = mesh.points + np.einsum("c,cnk->nk", u, g)
        np.testing.assert_allclose(body.deformed(u), want @ R.T + t, atol=1e-9 * np.abs(want).max())
    arc = ArcBody(60.0, 11.0, rings=30, around=12, frame=(R, t))
    base = ArcBody(60.0, 11.0, rings=30, around=12).deformed(None, None, np.array([0.3, 0.0, 0.954]))
    np.testing.assert_allclose(arc.deformed(None, None, R @ np.array([0.3, 0.0, 0.954])), base @ R.T + t, atol=1e-9)


def test_arc_body_ends_on_the_tracker_axis():
    body = ArcBody(60.0, 11.0, rings=30, around=12)
    theta, phi = 0.5, 1.0
    axis = np.array([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)])
    pts = body.deformed(None, None, axis).reshape(30, 12, 3)
    tip = pts[-1].mean(axis=0)
    rho = 60.0 / theta  # constant curvature: tip at rho (1 - cos t), rho sin t in the bending plane
    np.testing.assert_allclose(
        tip,
        [
            rho * (1 - math.cos(theta)) * math.cos(phi),
            rho * (1 - math.cos(theta)) * math.sin(phi),
            rho * math.sin(theta),
        ],
        atol=1e-9,
    )
    ring = pts[-1] - tip  # the tip ring is normal to the axis, radius 11
    np.testing.assert_allclose(ring @ axis, 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(ring, axis=1), 11.0)


def _track(cfg, steps=30, rate=50.0):
    """A small ci-like log: the tip bends towards +x over the run, pointing cast on S."""
    cavity = cavity_from_config(cfg.cavity)
    t = np.arange(steps) / rate
    theta = np.linspace(0.0, 0.3, steps)
    axis = np.stack([np.sin(theta), np.zeros(steps), np.cos(theta)], axis=1)
    pos = np.stack([60 / np.maximum(theta, 1e-9) * (1 - np.cos(theta)), np.zeros(steps), np.full(steps, 60.0)], 1)
    pos[0] = (0, 0, 60)
    hits = cavity.intersect(pos, axis)
    pointing = hits.points
    target = pointing + np.array([2.0, 1.0, 0.0])
    u = np.stack([np.linspace(0, 40, steps), np.zeros(steps), np.zeros(steps)], 1)
    nan3 = np.full((steps, 3), np.nan)
    s = {
        "time_s": t,
        "target_mm": target,
        "pointing_mm": pointing,
        "error_mm": np.linalg.norm(target - pointing, axis=1),
        "true_pointing_mm": nan3,
        "true_error_mm": np.full(steps, np.nan),
        "tip_position_mm": pos,
        "tip_axis": axis,
        "pressure_kpa": u,
        "command_kpa": u,
        "status": np.array(["ok"] * steps, dtype=object),
        "qp_status": np.array(["optimal"] * steps, dtype=object),
        "n_neighbours": np.full(steps, 8, np.int32),
        "fov_deg": np.full(steps, 20.0),
        "jacobian_cond": np.ones(steps),
        "step_seconds": np.zeros(steps),
    }
    ev = {k: np.array([], dtype=float if k == "time_s" else object) for k in schema.TRACK_EVENT_FIELDS}
    attrs = {
        "config_sha256": "x",
        "lookup_sha256": "",
        "truth_sha256": "",
        "link": "test",
        "status": "completed",
        "message": "",
        "rate_hz": rate,
        "u_max_kpa": 55.0,
        "n_chambers": 3,
        "trajectory_points": steps,
    }
    return schema.TrackData(steps=s, events=ev, attrs=attrs)


def test_frame_steps():
    t = np.arange(10) / 50.0  # 0 .. 0.18 s
    np.testing.assert_array_equal(frame_steps(t, None), np.arange(10))
    np.testing.assert_array_equal(frame_steps(t, 25.0), [0, 2, 4, 6, 8])  # 0, .04, ... .16 s


def test_png_frame_is_deterministic_and_not_empty(ci_config, tmp_path):
    data = _track(ci_config)
    cavity = cavity_from_config(ci_config.cavity)
    r = Renderer(data.steps, cavity, ArcBody(60, 11), SMALL, "test")
    a, b = r.render(5), r.render(5)
    assert a.shape == (360, 640, 3) and np.array_equal(a, b)
    empty = empty_frame(SMALL)
    assert np.mean(np.any(a != empty, axis=2)) > 0.2  # a fifth of the pixels differ from a blank frame
    assert not np.array_equal(r.render(0), r.render(29))  # the scene moves
    row = write_png(r, 0.1, tmp_path / "f.png")
    assert row == 5
    from PIL import Image

    assert np.array_equal(np.asarray(Image.open(tmp_path / "f.png"))[:, :, :3], a)


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_has_one_frame_per_step(ci_config, tmp_path, suffix):
    data = _track(ci_config, steps=12)
    r = Renderer(data.steps, cavity_from_config(ci_config.cavity), ArcBody(60, 11), SMALL)
    out = tmp_path / f"v{suffix}"
    assert write_video(r, out, 50.0) == 12
    if suffix == ".gif":
        from PIL import Image

        assert Image.open(out).n_frames == 12
    else:
        import imageio_ffmpeg

        assert imageio_ffmpeg.count_frames_and_secs(str(out))[0] == 12


def _files(ci_config, tmp_path, steps=20):
    _, sweep, _ = _linear_sweep(ci_config.robot)
    schema.write_sweep(tmp_path / "sweep.h5", sweep)
    schema.write_track(tmp_path / "track.h5", _track(ci_config, steps))
    cfg = ci_config.model_copy(
        update={"view": ci_config.view.model_copy(update={"width_px": 640, "height_px": 360, "camera_pixels": 48})}
    )
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    return tmp_path / "cfg.yaml"


def test_pvd_round_trips_through_meshio(ci_config, tmp_path):
    import xml.etree.ElementTree as ET

    import meshio

    from softnav.stages import VIEW
    from softnav.stages.base import RunContext
    from softnav.stages.view import ViewOptions, load_body

    cfg_file = _files(ci_config, tmp_path)
    info = VIEW.run(
        ci_config,
        {"track": tmp_path / "track.h5", "sweep": tmp_path / "sweep.h5"},
        None,
        RunContext(options=ViewOptions(pvd=tmp_path / "pv", fps=25.0)),
    )
    assert info.pvd == tmp_path / "pv" / "run.pvd" and cfg_file.exists()
    data = schema.read_track(tmp_path / "track.h5")
    frames = frame_steps(data.steps["time_s"], 25.0)
    sets = ET.parse(info.pvd).getroot().find("Collection").findall("DataSet")
    assert [float(d.get("timestep")) for d in sets] == pytest.approx(data.steps["time_s"][frames])
    body = load_body(ci_config, tmp_path / "sweep.h5")
    assert isinstance(body, SweepBody)
    for d, k in zip(sets, frames):
        m = meshio.read(tmp_path / "pv" / d.get("file"))
        u = data.steps["pressure_kpa"][k]
        np.testing.assert_allclose(m.points, body.deformed(u), atol=1e-9)
        np.testing.assert_allclose(m.point_data["displacement"], body.displacement(u), atol=1e-9)
        assert m.cells_dict["hexahedron20"].shape == (552, 20)
    cav = meshio.read(tmp_path / "pv" / "cavity.vtu")
    np.testing.assert_allclose(np.linalg.norm(cav.points - [0, 0, 100], axis=1), 150.0)
    traj = meshio.read(tmp_path / "pv" / "trajectory.vtu")
    np.testing.assert_allclose(traj.points, data.steps["target_mm"], atol=1e-9)
    assert len(traj.cells_dict["line"]) == len(traj.points) - 1
    pts = meshio.read(tmp_path / "pv" / "pointing.vtu")
    np.testing.assert_allclose(pts.points, data.steps["pointing_mm"], atol=1e-9)
    np.testing.assert_allclose(pts.point_data["error_mm"], data.steps["error_mm"])


def test_cli_view_writes_png_video_and_refuses_bad_input(ci_config, tmp_path):
    from softnav.cli import app

    cfg_file = _files(ci_config, tmp_path, steps=10)
    base = ["view", str(cfg_file), "--track", str(tmp_path / "track.h5"), "--sweep", str(tmp_path / "sweep.h5")]
    run = lambda *a: CliRunner().invoke(app, base + list(a))
    res = run("-o", str(tmp_path / "f.png"), "--time", "0.1")
    assert res.exit_code == 0, res.output
    assert "frame of step 5" in res.output and "sweep FEM displacements" in res.output
    res = run("-o", str(tmp_path / "v.gif"))
    assert res.exit_code == 0 and "10 frames" in res.output, res.output
    assert not list(tmp_path.glob(".*tmp-*"))  # written to a temporary sibling, renamed into place
    for args, message in (
        (("-o", str(tmp_path / "v.avi")), "expected a .mp4, .gif or .png file"),
        (("-o", str(tmp_path / "v.mp4"), "--time", "1"), "a single frame needs -o FILE.png"),
        ((), "nothing to write"),
        (("-o", str(tmp_path / "v.mp4"), "--fps", "0"), "--fps 0.0: must be > 0"),
    ):
        res = run(*args)
        assert res.exit_code == 2 and message in res.output and res.output.count("\n") == 1, (args, res.output)
    res = CliRunner().invoke(
        app, ["view", str(cfg_file), "--track", str(tmp_path / "nope.h5"), "-o", str(tmp_path / "x.png")]
    )
    assert res.exit_code == 2 and "no such file" in res.output
    # a sweep of another mesh is refused
    other = ci_config.model_copy(
        update={
            "robot": ci_config.robot.model_copy(
                update={"divisions": ci_config.robot.divisions.model_copy(update={"axial_layers": 6})}
            )
        }
    )
    _, sweep, _ = _linear_sweep(other.robot)
    schema.write_sweep(tmp_path / "other.h5", sweep)
    res = CliRunner().invoke(
        app,
        [
            "view",
            str(cfg_file),
            "--track",
            str(tmp_path / "track.h5"),
            "--sweep",
            str(tmp_path / "other.h5"),
            "-o",
            str(tmp_path / "x.png"),
        ],
    )
    assert res.exit_code == 2 and "solved on another mesh" in res.output


# ----------------------------------------------------------------------------- the status strip

CEILING = 53.5  # a u_max of 55 kPa less a 1.5 kPa sensor tolerance


def _events(*rows):
    cols = list(zip(*rows))
    return {
        "time_s": np.array(cols[0], float),
        "device": np.array(cols[1], object),
        "kind": np.array(cols[2], object),
        "detail": np.array(cols[3], object),
    }


def _eventful(cfg):
    """30 steps at 50 Hz (0 .. 0.58 s): armed at 0, a repeated reading at 0.10 s, vented by
    the host at t1 = 0.20 s, armed again at 0.25, chambers 0 and 2 at the ceiling 0.30-0.34 s,
    an OVERPRESSURE fault at t2 = 0.40 s (alarm, vent), cleared at 0.50 and armed at 0.52,
    the tracker refused (stale_pose) and the vent after the last step, at 0.59 s."""
    data = _track(cfg)
    s = data.steps
    s["status"][5] = "pose_repeated"  # t = 0.10
    s["command_kpa"] = np.zeros((30, 3))
    s["command_kpa"][15:18] = [CEILING, 10.0, CEILING]  # t = 0.30 .. 0.34
    s["command_kpa"][18] = [CEILING - 0.01, 0.0, 0.0]  # 10 Pa below: not at the ceiling
    data.events = _events(
        (0.0, "pump", "arm", "session=1"),
        (0.0, "host", "start", "armed; 29 steps at 50 Hz"),
        (0.2, "pump", "vent", "host"),
        (0.2, "host", "vent", "operator"),
        (0.25, "pump", "arm", "session=1"),
        (0.4, "pump", "alarm", "OVERPRESSURE: chamber 0 at 58.2 kPa"),
        (0.4, "pump", "vent", "fault OVERPRESSURE"),
        (0.5, "pump", "reset", "cleared OVERPRESSURE"),
        (0.52, "pump", "arm", "session=1"),
        (0.59, "host", "stale_pose", "no new tracker reading for 60 ms"),
        (0.59, "pump", "vent", "host"),
        (0.59, "host", "vent", "end of run"),
    )
    return data


def test_status_strip_follows_the_events_and_the_steps(ci_config):
    data = _eventful(ci_config)
    at = lambda t: log_state(data.steps, data.events, t, CEILING)
    assert at(-0.01) == RunState("not armed", "", (), CEILING, "ok", "")  # before the first event
    assert at(0.05) == RunState("armed", "", (), CEILING, "ok", "")
    assert at(0.10).tracker == "stale" and at(0.12).tracker == "ok"  # one repeated reading
    assert at(0.19).pump == "armed" and at(0.20).pump == "vented"  # vent at t1: shown from t1 on
    assert at(0.30) == RunState("armed", "", (0, 2), CEILING, "ok", "")  # re-armed, two at the ceiling
    assert at(0.36).saturated == ()  # 10 Pa below the ceiling is not at it
    assert at(0.39).fault == "" and at(0.40) == RunState("vented", "OVERPRESSURE", (), CEILING, "ok", "")
    assert at(0.48).fault == "OVERPRESSURE"  # latched until the reset
    assert at(0.50).fault == "" and at(0.52).pump == "armed" and at(0.58).tracker == "ok"
    end = at(np.inf)  # after the last step: the refused reading and the final vent
    assert end == RunState("vented", "", (), CEILING, "refused", "stale_pose")
    assert at(0.30).text() == "ARMED | no fault | at ceiling 53.5 kPa: chamber 0, 2 | tracker ok"
    assert end.text() == "VENTED | no fault | below ceiling 53.5 kPa | tracker refused: stale_pose"
    assert [lv for _, lv in at(0.40).pieces()] == ["off", "alarm", "ok", "ok"]
    # a device on a real port: only the host's events; the fault is in its stop message
    port = _events(
        (0.0, "host", "start", "armed"),
        (0.3, "host", "stop", "fault: SET_PRESSURE refused (FAULT_LATCHED); pump fault SENSOR, armed=False"),
        (0.31, "host", "vent_failed", "no reply"),
    )
    st = run_state(port, 1.0)
    assert (st.pump, st.fault) == ("vent not confirmed", "SENSOR") and st.pieces()[0] == ("VENT NOT CONFIRMED", "alarm")
    assert run_state(_events((0.0, "host", "stop", "fault: x; pump fault NONE, armed=True")), 1.0).fault == ""
    assert run_state(port, 1.0, [60.0, 0.0, 0.0]).saturated == ()  # no ceiling given: none


def test_strip_is_drawn_in_each_frame_and_the_last_frame_shows_the_end(ci_config, tmp_path):
    from PIL import Image

    data = _eventful(ci_config)
    r = Renderer(data.steps, cavity_from_config(ci_config.cavity), ArcBody(60, 11), SMALL, "t", data.events, CEILING)
    np.testing.assert_array_equal(frame_times(data.steps["time_s"], None)[:-1], data.steps["time_s"][:-1])
    assert frame_times(data.steps["time_s"], None)[-1] == np.inf

    def band(png):  # the strip's row: above the panels, below the title
        return np.asarray(Image.open(png))[: int(0.1 * SMALL.height_px), :, :3].reshape(-1, 3)

    def has(pixels, colour):
        rgb = np.array([int(colour[i : i + 2], 16) for i in (1, 3, 5)])
        return bool(np.any(np.all(pixels == rgb, axis=1)))

    assert write_png(r, 0.05, tmp_path / "ok.png") == 2
    assert [t.get_text() for t in r.strip] == ["ARMED", "no fault", "below ceiling 53.5 kPa", "tracker ok"]
    ok = band(tmp_path / "ok.png")
    assert has(ok, LEVEL_COLOURS["ok"]) and not has(ok, LEVEL_COLOURS["alarm"]) and not has(ok, LEVEL_COLOURS["warn"])
    write_png(r, 0.32, tmp_path / "sat.png")
    assert has(band(tmp_path / "sat.png"), LEVEL_COLOURS["warn"]) and r.strip[2].get_text().endswith("chamber 0, 2")
    write_png(r, 0.44, tmp_path / "fault.png")
    assert r.strip[1].get_text() == "fault OVERPRESSURE" and has(band(tmp_path / "fault.png"), LEVEL_COLOURS["alarm"])
    # the pieces sit side by side, left to right, apart
    x = [t.get_window_extent(r.canvas.get_renderer()) for t in r.strip]
    assert all(a.x1 < b.x0 for a, b in itertools.pairwise(x))
    r.render(r.n_frames - 1)
    assert r.strip[0].get_text() == "VENTED" and r.strip[3].get_text() == "tracker refused: stale_pose"


def test_true_error_is_labelled_simulated_only_for_a_simulated_robot(ci_config):
    data = _track(ci_config, steps=8)
    data.steps["true_error_mm"] = np.linspace(0.5, 1.0, 8)
    cavity = cavity_from_config(ci_config.cavity)
    labels = lambda r: [t.get_text() for t in r.ax_err.get_legend().get_texts()]
    sim = Renderer(data.steps, cavity, ArcBody(60, 11), SMALL, simulated=True)
    assert labels(sim) == ["pointing error (measured)", "true (simulated)"]
    np.testing.assert_allclose(sim.ax_err.get_lines()[1].get_ydata(), data.steps["true_error_mm"])
    real = Renderer(data.steps, cavity, ArcBody(60, 11), SMALL, simulated=False)
    assert labels(real) == ["pointing error (measured)"]
    assert is_simulated({"link": "simulated pty /dev/pts/3"}) and not is_simulated({"link": "/dev/ttyUSB0"})
    assert not is_simulated({"link": "simulated pty /dev/pts/3", "simulated": 0})


def test_view_stage_draws_the_log_state_and_the_config_ceiling(ci_config, tmp_path):
    """softnav view of a track.h5 with a fault and a command at the config's ceiling
    (robot.u_max_kpa 55 less plant.sensor_tolerance_kpa 1.5, below u_max): both are in the
    frame's strip."""
    from PIL import Image

    from softnav.config import pressure_ceiling_kpa
    from softnav.stages import VIEW
    from softnav.stages.base import RunContext
    from softnav.stages.view import ViewOptions

    cfg = ci_config.model_copy(
        update={
            "view": ci_config.view.model_copy(update={"width_px": 640, "height_px": 360, "camera_pixels": 24}),
            "plant": ci_config.plant.model_copy(update={"sensor_tolerance_kpa": 1.5}),
        }
    )
    ceiling = pressure_ceiling_kpa(cfg)
    assert ceiling == 53.5 and cfg.robot.u_max_kpa == 55.0
    data = _track(cfg, steps=10)
    data.steps["command_kpa"][:] = [0.0, ceiling, 0.0]
    data.events = _events((0.0, "pump", "arm", ""), (0.1, "pump", "alarm", "SENSOR_PV: chamber 1"))
    schema.write_track(tmp_path / "track.h5", data)
    VIEW.run(cfg, {"track": tmp_path / "track.h5"}, tmp_path / "f.png", RunContext(options=ViewOptions(time_s=0.12)))
    top = np.asarray(Image.open(tmp_path / "f.png"))[:36, :, :3].reshape(-1, 3)
    for level in ("alarm", "warn"):  # the fault and the saturated chamber 1
        rgb = [int(LEVEL_COLOURS[level][i : i + 2], 16) for i in (1, 3, 5)]
        assert np.any(np.all(top == rgb, axis=1)), level


def test_the_wall_force_is_drawn_where_the_log_has_one(ci_config):
    data = _track(ci_config)
    n = len(data.steps["time_s"])
    wall = np.zeros((n, 3))
    wall[10:] = (-0.05, 0.0, 0.0)  # the wall pushes back along -x from step 10 on
    steps = dict(data.steps, true_contact_force_n=wall)
    r = Renderer(steps, cavity_from_config(ci_config.cavity), ArcBody(60, 11), SMALL, "test")
    r.render(5)
    assert r.wall_arrow.get_xydata().size == 0 and "wall" not in r.cam_text.get_text()  # no push yet
    r.render(20)
    tip = steps["tip_position_mm"][20]
    ends, _ = r.view.project(np.vstack([tip, tip + np.array([-5.0, 0.0, 0.0])]))
    np.testing.assert_allclose(r.wall_arrow.get_xydata(), ends, atol=1e-9)  # 0.05 N: 5 mm along the push
    assert "wall 50 mN" in r.cam_text.get_text()
