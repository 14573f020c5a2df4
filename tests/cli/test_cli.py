"""Every command of the CLI, run as a user runs it (Typer's CliRunner, or a subprocess for the
long-running pump-sim), on tiny inputs; and the promise of the README: any bad value in any
config section exits with code 2 and one line naming the file and key, before anything is
written, whichever command loads the config."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from softnav.cli import app

ROOT = Path(__file__).resolve().parents[2]
CI = ROOT / "configs" / "ci.yaml"


def _cli(*args):
    res = CliRunner().invoke(app, [str(a) for a in args])
    return res.exit_code, res.output.strip().splitlines()


def _config(tmp_path: Path, edit=None, name="cfg.yaml") -> Path:
    data = yaml.safe_load(CI.read_text())
    if edit is not None:
        edit(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _set(dotted: str, value):
    def edit(data):
        node = data
        *parents, last = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value

    return edit


# every section, every kind of bad value: (edit, text the one line must contain)
BAD_VALUES = [
    (_set("track.pose_filter", "kalman"), "track.pose_filter = 'kalman'"),
    (_set("controller.fov_half_angle_deg", 50.0), "fov_half_angle_deg = 50.0: above fov_max_deg"),
    (_set("controller.fov_max_deg", 95.0), "controller.fov_max_deg = 95.0"),
    (_set("controller.jacobian", "exact"), "controller.jacobian = 'exact'"),
    (_set("controller.h_min", 3), "controller.h_min = 3"),
    (_set("track.timeout_s", 0.2), "track.timeout_s = 0.2"),
    (_set("track.rate_hz", -20.0), "track.rate_hz = -20.0"),
    (_set("plant.watchdog_s", float("nan")), "plant.watchdog_s"),
    (_set("plant.hysteresis_kpa", 80.0), "plant.hysteresis_kpa = 80.0"),
    (_set("solver.tol_force", float("inf")), "solver.tol_force"),
    (_set("solver.gravity_direction", [0.0, 0.0, 0.0]), "gravity_direction"),
    (_set("robot.material.law", "ogden"), "robot.material.law = 'ogden'"),
    (_set("sweep.points_per_axis", 1), "sweep.points_per_axis = 1"),
    (_set("sweep.holdout_points", -1), "sweep.holdout_points = -1"),
    (_set("sweep.holdout_seed", 1.5), "sweep.holdout_seed = 1.5"),
    (_set("lookup.points_per_axis", 1), "lookup.points_per_axis = 1"),
    (_set("lookup.density", 31), "lookup.density"),
    (_set("cavity.diameter_mm", -300.0), "cavity.diameter_mm = -300.0"),
    (_set("cavity.shape", "cube"), "cavity.shape = 'cube'"),
    (
        lambda d: d.update(cavity={"shape": "mesh", "mesh_file": "nope.stl"}),
        "cavity.mesh_file = 'nope.stl': no such file",
    ),
    (_set("trajectory.kind", "circle"), "trajectory.kind = 'circle'"),
    (lambda d: d.update(trajectory={"kind": "csv", "csv_file": "path.csv"}), "trajectory.csv_file = 'path.csv'"),
    (_set("trajectory.helix_end_deg", 2.0), "helix_end_deg"),
    (_set("robot.geometry.length_mm", -60.0), "robot.geometry.length_mm = -60.0"),
    (_set("robot.material.density_kg_m3", -1.0), "robot.material.density_kg_m3 = -1.0"),
    (_set("robot.divisions.chamber_segments", 12), "chamber_segments"),
    (_set("robot.u_max_kpa", 0.0), "robot.u_max_kpa = 0.0"),
    (_set("controlr", {}), "controlr"),
]


@pytest.mark.parametrize("edit, text", BAD_VALUES, ids=[t for _, t in BAD_VALUES])
def test_mesh_refuses_any_bad_value_in_any_section(tmp_path, edit, text):
    cfg = _config(tmp_path, edit)
    out = tmp_path / "mesh"
    code, lines = _cli("mesh", cfg, "-o", out)
    assert code == 2 and len(lines) == 1, lines
    assert str(cfg) in lines[0] and text in lines[0], lines[0]
    assert not out.exists()  # nothing written


def test_every_command_refuses_a_bad_config_the_same_way(tmp_path):
    cfg = _config(tmp_path, _set("track.pose_filter", "kalman"))
    x = tmp_path / "x.h5"
    for args in (
        ["mesh", cfg, "-o", tmp_path / "m"],
        ["solve", cfg, "--pressure", "1,0,0"],
        ["sweep", cfg, "-o", x],
        ["lookup", cfg, "--sweep", x, "-o", x],
        ["track", cfg, "--lookup", x, "-o", x],
        ["pump-sim", cfg],
        ["report", cfg, "--sweep", x, "--track", x, "-o", tmp_path / "r"],
    ):
        code, lines = _cli(*args)
        assert code == 2 and len(lines) == 1 and "track.pose_filter = 'kalman'" in lines[0], (args, lines)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.yaml"]


def _refused(tmp_path, args, *texts):
    """Run a command that must refuse its input: exit 2, one line naming ``texts``, and the
    folder exactly as it was (nothing written, nothing removed)."""
    before = {p: p.read_bytes() if p.is_file() else None for p in tmp_path.rglob("*")}
    code, lines = _cli(*args)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (args, lines)
    for text in texts:
        assert text in lines[0], (text, lines[0])
    assert {p: p.read_bytes() if p.is_file() else None for p in tmp_path.rglob("*")} == before
    return lines[0]


# strict types: a string, a boolean or a float where the model takes another kind is
# refused, never converted (lax pydantic read "8" as 8, "no" as False and `true` as 1)
STRICT_VALUES = [
    ("robot.divisions.axial_layers", "8", "robot.divisions.axial_layers = '8': Input should be a valid integer"),
    ("robot.divisions.axial_layers", True, "robot.divisions.axial_layers = True: Input should be a valid integer"),
    ("robot.divisions.cap_layers", 2.0, "robot.divisions.cap_layers = 2.0: Input should be a valid integer"),
    ("sweep.store_displacements", "no", "sweep.store_displacements = 'no': Input should be a valid boolean"),
    ("sweep.symmetry_copies", 1, "sweep.symmetry_copies = 1: Input should be a valid boolean"),
    ("robot.u_max_kpa", "55", "robot.u_max_kpa = '55': Input should be a valid number"),
    ("controller.gain", True, "controller.gain = True: Input should be a valid number"),
    ("solver.gravity_direction", [0, 0, "-1"], "solver.gravity_direction.2 = '-1'"),
    ("plant.seed", "3", "plant.seed = '3': Input should be a valid integer"),
    ("cavity.mesh_file", 7, "cavity.mesh_file = 7: Input should be a valid string"),
    ("name", 12, "name = 12: Input should be a valid string"),
]


@pytest.mark.parametrize("key, value, text", STRICT_VALUES, ids=[f"{k}={v!r}" for k, v, _ in STRICT_VALUES])
def test_values_of_the_wrong_kind_are_refused_not_converted(tmp_path, key, value, text):
    cfg = _config(tmp_path, _set(key, value))
    _refused(tmp_path, ["mesh", cfg, "-o", tmp_path / "mesh"], str(cfg), text)


def test_integers_stay_accepted_for_float_keys(tmp_path):
    """YAML ``55`` for a float key is the same config as ``55.0``."""
    from softnav.config import load_config

    ints = _config(
        tmp_path,
        lambda d: d["robot"].update(u_max_kpa=55, material={"shear_modulus_mpa": 0.038, "bulk_modulus_mpa": 19}),
    )
    cfg = load_config(ints)
    assert cfg.robot == load_config(CI).robot and type(cfg.robot.u_max_kpa) is float


# physical rules across keys. Sphere: the ci robot at rest is the cylinder r = 11 mm,
# 0 <= z <= 60 mm; about the default centre (0, 0, 100) its farthest point is the base rim,
# sqrt(11^2 + 100^2) = 100.603 mm away, so with 1 mm clearance the sphere needs a diameter
# of at least 2 x 101.603 = 203.21 mm
CROSS_FIELD = [
    (_set("robot.material.bulk_modulus_mpa", 0.7), "robot.material.bulk_modulus_mpa = 0.7: K / mu0 = 18.4"),
    (_set("robot.material.bulk_modulus_mpa", 0.03), "needs K >= 20 mu0 = 0.76 MPa"),
    (_set("cavity.diameter_mm", 203.1), "cavity.diameter_mm = 203.1: too small to hold robot at rest"),
    (
        lambda d: d.update(cavity={"center_mm": [0.0, 0.0, 200.0], "diameter_mm": 400.0}),
        "cavity.diameter_mm = 400.0: too small to hold robot at rest",
    ),
    (_set("cavity.center_mm", [140.0, 0.0, 30.0]), "cavity.center_mm = [140.0, 0.0, 30.0]"),
]


@pytest.mark.parametrize("edit, text", CROSS_FIELD, ids=[t for _, t in CROSS_FIELD])
def test_physical_rules_across_keys(tmp_path, edit, text):
    cfg = _config(tmp_path, edit)
    _refused(tmp_path, ["mesh", cfg, "-o", tmp_path / "mesh"], str(cfg), text)


def test_physical_rules_accept_their_boundary():
    """Just inside both limits: K / mu = 20.3 and a diameter of 203.3 mm (see CROSS_FIELD)."""
    from softnav.config import Config

    data = yaml.safe_load(CI.read_text())
    data["robot"]["material"]["bulk_modulus_mpa"] = 0.77
    data["cavity"] = {"diameter_mm": 203.3}
    cfg = Config.model_validate(data)
    assert (cfg.robot.material.bulk_modulus_mpa, cfg.cavity.diameter_mm) == (0.77, 203.3)


def test_the_simulated_robot_must_fit_the_cavity_too(tmp_path):
    data = yaml.safe_load((ROOT / "configs" / "ci_fabricated.yaml").read_text())
    data["plant"]["robot"]["geometry"]["length_mm"] = 210.0  # tip rim 110.5 mm from the centre
    data["cavity"] = {"diameter_mm": 203.3}  # holds the model's 60 mm robot
    cfg = tmp_path / "fab.yaml"
    cfg.write_text(yaml.safe_dump(data))
    line = _refused(tmp_path, ["mesh", cfg, "-o", tmp_path / "mesh"], "too small to hold plant.robot at rest")
    assert "hold robot " not in line


def test_every_error_of_a_config_in_one_line(tmp_path):
    def edit(d):
        d["robot"]["divisions"]["axial_layers"] = "8"
        d["sweep"]["store_displacements"] = "no"
        d["controller"]["weighting"] = "gausian"
        d["track"]["rate_hz"] = -20.0

    cfg = _config(tmp_path, edit)
    line = _refused(tmp_path, ["mesh", cfg, "-o", tmp_path / "mesh"], f"{cfg}: 4 errors: ")
    for key in (
        "robot.divisions.axial_layers = '8'",
        "sweep.store_displacements = 'no'",
        "controller.weighting = 'gausian'",
        "track.rate_hz = -20.0",
    ):
        assert key in line
    # the rules across sections, once every value is valid: all of them too
    cfg = _config(
        tmp_path,
        lambda d: (
            d["controller"].update(h_min=3),
            d["track"].update(timeout_s=0.2),
            d.update(cavity={"diameter_mm": 150.0}),
        ),
        name="cross.yaml",
    )
    line = _refused(tmp_path, ["mesh", cfg, "-o", tmp_path / "mesh"], f"{cfg}: 4 errors: ")
    assert "controller.h_min = 3" in line and "track.timeout_s = 0.2" in line and "cavity.diameter_mm = 150.0" in line
    # a retried GET_POSE is answered with its first timestamp: the clock check allows for it
    assert "track.clock_tolerance_s = 0.25: must exceed timeout_s * (1 + retries) = 0.8 s" in line


def test_a_config_that_is_not_utf8_or_unreadable_is_one_line(tmp_path):
    latin1 = tmp_path / "latin1.yaml"
    latin1.write_bytes(CI.read_bytes().replace(b"# Small", "# Caf\u00e9 small".encode("latin-1"), 1))
    _refused(tmp_path, ["mesh", latin1, "-o", tmp_path / "mesh"], str(latin1), "line 1: not UTF-8 text (byte 0xe9)")
    folder = tmp_path / "folder.yaml"
    folder.mkdir()
    _refused(tmp_path, ["mesh", folder, "-o", tmp_path / "mesh"], str(folder), "cannot read")
    pipeline = tmp_path / "p.yaml"
    pipeline.write_bytes(b"name: p\nconfig: \xff.yaml\n")
    _refused(tmp_path, ["run", pipeline], str(pipeline), "not UTF-8")


def test_pipeline_and_study_files_are_strict_too(tmp_path):
    pipeline = tmp_path / "p.yaml"
    pipeline.write_text(f"name: p\nconfig: {CI}\nworkers: '2'\n")
    _refused(tmp_path, ["run", pipeline], str(pipeline), "workers = '2': Input should be a valid integer")


def test_outputs_that_collide_with_existing_files_or_folders(tmp_path):
    cfg = _config(tmp_path)
    (tmp_path / "taken").write_text("a result of another run\n")
    (tmp_path / "folder.h5").mkdir()
    (tmp_path / "folder.h5" / "kept.txt").write_text("kept\n")
    taken, folder = tmp_path / "taken", tmp_path / "folder.h5"
    _refused(tmp_path, ["mesh", cfg, "-o", taken], f"-o {taken}: is an existing file; this output is a folder")
    _refused(tmp_path, ["report", cfg, "--sweep", folder, "--track", folder, "-o", taken], "-o", "existing file")
    _refused(tmp_path, ["sweep", cfg, "-o", folder], f"-o {folder}: is an existing folder; this output is a file")
    _refused(
        tmp_path, ["lookup", cfg, "--sweep", folder, "-o", taken / "lookup.h5"], f"{taken} is a file, not a folder"
    )
    _refused(tmp_path, ["solve", cfg, "--pressure", "1,0,0", "--vtu", folder], "--vtu", "existing folder")


def test_help_and_version():
    from softnav import __version__

    code, lines = _cli("--version")
    assert code == 0 and lines == [__version__]
    for cmd in ("mesh", "solve", "sweep", "lookup", "track", "pump-sim", "report", "run", "study"):
        res = CliRunner().invoke(app, [cmd, "--help"])
        assert res.exit_code == 0 and "Usage" in res.output and len(res.output) > 200, cmd


def test_mesh_writes_files_paraview_and_h5py_open(tmp_path):
    import meshio

    from softnav.io.schema import read_mesh

    out = tmp_path / "mesh"
    code, lines = _cli("mesh", CI, "-o", out)
    assert code == 0 and "hexahedra" in lines[-1]
    mesh = read_mesh(out / "mesh.h5")
    vtu = meshio.read(out / "mesh.vtu")
    assert len(vtu.points) == len(mesh.points)
    summary = json.loads((out / "mesh_summary.json").read_text())
    assert summary["hexahedra"] == len(mesh.hexes) and summary["min_scaled_jacobian"] > 0
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_solve_rejects_a_pressure_outside_the_limits(tmp_path):
    code, lines = _cli("solve", CI, "--pressure", "60,0,0")
    assert code == 2 and "outside [0, u_max_kpa = 55.0]" in lines[0]
    code, lines = _cli("solve", CI, "--pressure", "1,0")
    assert code == 2 and "expected 3 values" in lines[0]
    code, lines = _cli("solve", CI, "--pressure", "a,b,c")
    assert code == 2 and "comma-separated" in lines[0]


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """sweep -> lookup -> track -> report through the CLI, on a 3 x 3 grid of the ci robot (the
    simulated robot interpolates the same sweep: its RBF needs >= 6 samples per sector)."""
    d = tmp_path_factory.mktemp("chain")
    cfg = _config(
        d, lambda c: (c["sweep"].update(points_per_axis=3, store_displacements=True), c["track"].update(max_steps=20))
    )
    results = {"cfg": cfg}
    for name, args in (
        ("sweep", ["sweep", cfg, "-o", d / "sweep.h5", "--workers", "0"]),
        ("lookup", ["lookup", cfg, "--sweep", d / "sweep.h5", "-o", d / "lookup.h5"]),
        (
            "track",
            [
                "track",
                cfg,
                "--lookup",
                d / "lookup.h5",
                "--truth",
                d / "sweep.h5",
                "-o",
                d / "track.h5",
                "--no-progress",
            ],
        ),
        ("report", ["report", cfg, "--sweep", d / "sweep.h5", "--track", d / "track.h5", "-o", d / "report"]),
    ):
        results[name] = _cli(*args)
    return d, results


@pytest.mark.slow
def test_sweep_lookup_track_report_commands(chain):
    from softnav.io import schema

    d, r = chain
    for name in ("sweep", "lookup", "track", "report"):
        assert r[name][0] == 0, (name, r[name][1])
    assert "6 points solved" in r["sweep"][1][-1] and "0 not converged" in r["sweep"][1][-1]
    assert "samples" in r["lookup"][1][-1] and "hits" in r["lookup"][1][-1]
    assert "completed" in r["track"][1][-1] and "RMS" in r["track"][1][-1]
    sweep, lookup, track = (
        schema.read_sweep(d / "sweep.h5"),
        schema.read_lookup(d / "lookup.h5"),
        schema.read_track(d / "track.h5"),
    )
    assert sweep.samples["converged"].all() and lookup.n_samples == sweep.n_samples
    assert track.n_steps == 20 and np.all(track.steps["command_kpa"] <= 55.0)
    stats = json.loads((d / "report" / "stats.json").read_text())
    assert stats["n_steps"] == 20 and "RMS" in r["report"][1][-1] and "(20 steps)" in r["report"][1][-1]
    for fig in ("fig6_angles", "fig7_shapes", "fig8_trajectory", "fig9_error"):
        assert (d / "report" / f"{fig}.png").stat().st_size > 5000
    # a second sweep over the same output is up to date, not recomputed
    code, lines = _cli("sweep", r["cfg"], "-o", d / "sweep.h5", "--workers", "0")
    assert code == 0 and "up to date" in lines[-1]
    # a lookup of another config's sweep for report: refused with exit 2, the report kept
    other = _config(d, _set("robot.geometry.length_mm", 50.0), name="other.yaml")
    code, lines = _cli("report", other, "--sweep", d / "sweep.h5", "--track", d / "track.h5", "-o", d / "report")
    assert code == 2 and len(lines) == 1 and "another mesh" in lines[0]
    assert (d / "report" / "stats.json").exists()


@pytest.mark.slow
def test_pump_sim_serves_until_sigterm(chain):
    """The pump-sim command prints its pty path, answers a host, and stops cleanly on SIGTERM."""
    from softnav.plant.clients import PumpClient
    from softnav.plant.link import open_link

    d, r = chain
    assert r["sweep"][0] == 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "softnav", "pump-sim", str(r["cfg"]), "--truth", str(d / "sweep.h5")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        with open_link(path) as link:
            pump = PumpClient(link, 3, 0.2, u_max_kpa=55.0)
            pump.hello()
            assert not pump.state().armed
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "stopped after" in err and "replies" in err


def test_solve_json_and_vtu(tmp_path):
    """One solve through the CLI: the JSON keys, the mirror symmetry of single-chamber
    bending (steering 180 deg: straight away from chamber 1), tension-only fibres
    (truss_force_n[0] >= 0), and a deformed VTU that meshio reads."""
    import meshio

    vtu = tmp_path / "deformed.vtu"
    res = CliRunner().invoke(app, ["solve", str(CI), "--pressure", "30,0,0", "--json", "--vtu", str(vtu)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["model"] == "fem" and out["converged"] and out["pressure_kpa"] == [30.0, 0.0, 0.0]
    assert abs((out["steering_angle_deg"] % 360.0) - 180.0) < 0.1
    assert 5.0 < out["bending_angle_deg"] < 60.0
    lo, hi = out["truss_force_n"]
    assert 0.0 <= lo < hi
    assert np.array(out["dpos_du_mm_per_kpa"]).shape == (3, 3)
    assert len(meshio.read(vtu).points) > 0
