"""Report: statistics against independent formulas; figures are valid PNG/PDF files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from softnav.errors import InputError
from softnav.report import figures
from softnav.report.stats import error_stats, paper_comparison, stats_markdown
from softnav.stages.base import RunContext

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PDF_MAGIC = b"%PDF-"


def test_stats_hand_computed():
    e = [1.0, 2.0, 3.0, 4.0, 15.0]
    s = error_stats(e, time_s=[0.0, 0.5, 1.0, 1.5, 2.0])
    assert s["error_mean_mm"] == pytest.approx(25 / 5)
    # population variance: ((1-5)^2 + (2-5)^2 + (3-5)^2 + (4-5)^2 + (15-5)^2) / 5 = 130 / 5
    assert s["error_std_mm"] == pytest.approx(math.sqrt(26.0))
    assert s["error_rms_mm"] == pytest.approx(math.sqrt((1 + 4 + 9 + 16 + 225) / 5))
    # linear percentile: rank 0.95 * 4 = 3.8 -> 4 + 0.8 * (15 - 4)
    assert s["error_p95_mm"] == pytest.approx(4 + 0.8 * 11)
    assert s["error_max_mm"] == 15.0
    assert s["within_10mm_fraction"] == pytest.approx(4 / 5)
    assert s["n_steps"] == 5 and s["duration_s"] == 2.0


def test_stats_boundary_and_invalid():
    s = error_stats([10.0, 10.0000001, np.nan, 0.0])
    assert s["n_steps"] == 3 and s["n_invalid"] == 1
    assert s["within_10mm_fraction"] == pytest.approx(2 / 3)  # 10 mm itself is inside the band
    with pytest.raises(ValueError):
        error_stats([])
    with pytest.raises(ValueError):
        error_stats([1.0, -1.0])
    with pytest.raises(ValueError):
        error_stats([1.0, 2.0], time_s=[0.0])


def test_stats_random_against_numpy_definitions():
    rng = np.random.default_rng(3)
    e = np.abs(rng.normal(4.0, 3.0, 1000))
    s = error_stats(e)
    n = len(e)
    mean = sum(e) / n
    assert s["error_mean_mm"] == pytest.approx(mean)
    assert s["error_std_mm"] == pytest.approx(math.sqrt(sum((x - mean) ** 2 for x in e) / n))
    assert s["error_rms_mm"] == pytest.approx(math.sqrt(sum(x * x for x in e) / n))
    srt = sorted(e)
    r = 0.95 * (n - 1)
    lo = int(r)
    assert s["error_p95_mm"] == pytest.approx(srt[lo] + (r - lo) * (srt[lo + 1] - srt[lo]))
    assert s["within_10mm_fraction"] == pytest.approx(sum(x <= 10 for x in e) / n)


def test_paper_comparison_and_markdown():
    s = error_stats([1.0, 2.0, 3.0])
    cmp = paper_comparison(s)
    assert cmp["error_std_mm"]["meets"] and cmp["within_10mm_fraction"]["meets"]
    md = stats_markdown(s, "t")
    assert "| standard deviation (mm) | 0.816 | < 6 |" in md
    assert md.count("\n|") >= 9


def test_pressure_grid_and_boundary_faces():
    p = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0], [0, 0, 10]], float)
    x, y, g = figures.pressure_grid(p, np.arange(5.0))
    assert list(x) == [0, 10] and list(y) == [0, 10]
    assert g.tolist() == [[0.0, 1.0], [2.0, 3.0]]  # sample 4 pressurises chamber 3: left out
    # two hexes sharing one face: 12 - 2 boundary faces
    idx = lambda i, j, k: i + 3 * j + 6 * k
    hexes = np.array(
        [
            [
                idx(i, 0, 0),
                idx(i + 1, 0, 0),
                idx(i + 1, 1, 0),
                idx(i, 1, 0),
                idx(i, 0, 1),
                idx(i + 1, 0, 1),
                idx(i + 1, 1, 1),
                idx(i, 1, 1),
            ]
            for i in range(2)
        ]
    )
    assert len(figures.boundary_faces(hexes)) == 10


# ----------------------------------------------------------------------------- files


def _synthetic_sweep(path, cfg, mesh, levels=5):
    from softnav.io.schema import SWEEP_FIELDS, SweepData, write_sweep

    n = cfg.robot.geometry.n_chambers
    lv = np.linspace(0, cfg.robot.u_max_kpa, levels)
    a, b = np.meshgrid(lv, lv, indexing="ij")
    M = a.size
    p = np.zeros((M, n))
    p[:, 0], p[:, 1] = a.ravel(), b.ravel()
    samples = {}
    for name, (dtype, trailing) in SWEEP_FIELDS.items():
        shape = (M, *(n if d == "N" else d for d in trailing))
        samples[name] = np.zeros(shape, dtype=dtype)
    samples["pressure_kpa"] = p
    samples["bending_deg"] = np.hypot(p[:, 0], p[:, 1]) * 0.8
    samples["steering_deg"] = np.degrees(np.arctan2(p[:, 1], p[:, 0] + 1e-9))
    samples["converged"][:] = True
    disp = np.zeros((M, len(mesh.points), 3), "f4")
    z = mesh.points[:, 2] / mesh.points[:, 2].max()
    for i in range(M):
        disp[i, :, 0] = 20 * z**2 * p[i, 0] / cfg.robot.u_max_kpa
    attrs = {"config_sha256": "0" * 64, "u_max_kpa": cfg.robot.u_max_kpa, "n_solved": M, **HOLDOUT}
    write_sweep(path, SweepData(samples=samples, attrs=attrs, displacement_mm=disp))


#: a held-out table error as softnav.sweep.holdout.summary writes it into sweep.h5
HOLDOUT = {
    "holdout_points": 12,
    "holdout_converged": 11,
    "holdout_position_max_mm": 0.0312,
    "holdout_position_rms_mm": 0.0107,
    "holdout_axis_max_deg": 0.0456,
    "holdout_axis_rms_deg": 0.0213,
}
#: the report fixture's summary line
LINES: dict = {}


def _synthetic_track(path, T=120, n_approach=0, true_scale=None):
    t = np.arange(T) / 20.0
    s = np.linspace(0, 2 * np.pi, T)
    c, r = np.array([0.0, 0.0, 100.0]), 150.0
    d = np.column_stack([0.3 * np.sin(s), 0.3 * np.sin(s) * np.cos(s), np.ones(T)])
    d /= np.linalg.norm(d, axis=1)[:, None]
    target = c + r * d
    pointing = target + np.column_stack([np.cos(3 * s), np.sin(3 * s), 0 * s]) * 3.0
    from softnav.io.schema import TrackData, write_track

    cols = {
        "time_s": t,
        "target_mm": target,
        "pointing_mm": pointing,
        "error_mm": np.linalg.norm(pointing - target, axis=1),
    }
    if n_approach:  # a lead-in 50 mm off the path, to be left out of the statistics
        cols["error_mm"][:n_approach] = 50.0
        cols["status"] = np.array(["approach"] * n_approach + ["ok"] * (T - n_approach), dtype=object)
    cols["true_error_mm"] = cols["error_mm"] * true_scale if true_scale is not None else np.full(T, np.nan)
    data = TrackData.blank(T, 3, cols, trajectory_points=T)
    write_track(path, data)


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory, ci_config):
    from softnav.mesh.build import build_mesh

    d = tmp_path_factory.mktemp("report")
    _synthetic_sweep(d / "sweep.h5", ci_config, build_mesh(ci_config.robot))
    _synthetic_track(d / "track.h5")
    summary = _report().run(ci_config, {"sweep": d / "sweep.h5", "track": d / "track.h5"}, d / "out", RunContext())
    LINES["report"] = summary.line()
    return d, summary.stats


def _report():
    """The report stage without Fig. 7's fall-back FEM solves (the synthetic sweep has no mesh)."""
    from softnav.stages.report import ReportStage

    stage = ReportStage()
    stage.solve_missing = False
    return stage


@pytest.mark.parametrize("stem", ["fig6_angles", "fig7_shapes", "fig8_trajectory", "fig9_error"])
def test_report_figures_are_png_and_pdf(report_dir, stem):
    d, _ = report_dir
    png, pdf = (d / "out" / f"{stem}.png").read_bytes(), (d / "out" / f"{stem}.pdf").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 5000
    assert pdf.startswith(PDF_MAGIC) and pdf.rstrip().endswith(b"%%EOF")


def test_report_stats_files(report_dir):
    d, st = report_dir
    doc = json.loads((d / "out" / "stats.json").read_text())
    for key in (
        "error_mean_mm",
        "error_std_mm",
        "error_rms_mm",
        "error_p95_mm",
        "error_max_mm",
        "within_10mm_fraction",
        "n_steps",
        "duration_s",
    ):
        assert doc[key] == pytest.approx(st[key])
    assert doc["error_mean_mm"] == pytest.approx(3.0) and doc["within_10mm_fraction"] == 1.0
    assert doc["paper"]["error_std_mm"]["paper"] == "< 6"
    assert "| RMS error (mm) |" in (d / "out" / "stats.md").read_text()
    assert not list((d / "out").glob(".*tmp*"))


def test_report_prints_the_tables_held_out_error(report_dir):
    d, _ = report_dir
    doc = json.loads((d / "out" / "stats.json").read_text())
    assert doc["table_error"] == HOLDOUT
    md = (d / "out" / "stats.md").read_text()
    assert "held-out pressures (11 of 12)" in md
    assert "| tip position (mm) | 0.0312 | 0.0107 |" in md and "| tip axis (deg) | 0.0456 | 0.0213 |" in md
    line = "table held-out error max 0.031 mm / 0.046 deg, RMS 0.011 mm / 0.021 deg (11 of 12 points)"
    assert line in LINES["report"]


def test_report_bad_inputs(tmp_path, ci_config, report_dir):
    from softnav.io.schema import read_sweep, read_track, write_sweep

    d, _ = report_dir
    data = read_sweep(d / "sweep.h5")
    data.attrs = {"config_sha256": data.attrs["config_sha256"], "mesh_sha256": "f" * 64}
    write_sweep(tmp_path / "other.h5", data)
    with pytest.raises(InputError, match="another mesh"):
        _report().run(
            ci_config, {"sweep": tmp_path / "other.h5", "track": d / "track.h5"}, tmp_path / "o", RunContext()
        )
    assert not (tmp_path / "o").exists()

    with pytest.raises(InputError, match="no such file"):
        read_track(tmp_path / "nope.h5")
    with h5py.File(tmp_path / "t.h5", "w") as f:
        f.create_group("track")["time_s"] = np.arange(3.0)
    with pytest.raises(InputError, match="expected a softnav 'track' file"):
        read_track(tmp_path / "t.h5")


def test_compare_stats_tolerances():
    from softnav.report.stats import compare_stats

    ref = {"error_rms_mm": 2.0, "within_10mm_fraction": 0.9, "true_error_rms_mm": None}
    # the measured run-to-run spread (RMS full range 1.1 % over 12 runs) passes ...
    assert compare_stats({"error_rms_mm": 2.0 * 1.011, "within_10mm_fraction": 0.9}, ref) == []
    # ... and so does 7.9 %, while a 20 % regression (the requirement) and 8.1 % fail
    assert compare_stats({"error_rms_mm": 2.0 * 1.079, "within_10mm_fraction": 0.9}, ref) == []
    for factor in (1.2, 1.081, 0.8):
        assert compare_stats({"error_rms_mm": 2.0 * factor, "within_10mm_fraction": 0.9}, ref), factor
    bad = compare_stats({"error_rms_mm": 3.1, "within_10mm_fraction": 0.8}, ref)
    assert len(bad) == 2 and bad[0].startswith("error_rms_mm = 3.1, reference 2")
    assert compare_stats({}, ref)  # a missing statistic fails (a null reference value is skipped)


def test_report_true_error_and_approach(tmp_path, ci_config, report_dir):
    """The approach steps (status "approach", 50 mm off) are left out and their length
    reported; the true error's statistics by hand: it is half the measured 3.0 mm."""
    d, _ = report_dir
    _synthetic_track(tmp_path / "track.h5", T=120, n_approach=10, true_scale=0.5)
    st = (
        _report()
        .run(ci_config, {"sweep": d / "sweep.h5", "track": tmp_path / "track.h5"}, tmp_path / "o", RunContext())
        .stats
    )
    doc = json.loads((tmp_path / "o" / "stats.json").read_text())
    assert doc["n_steps"] == 110 and doc["approach_steps"] == 10
    assert doc["approach_duration_s"] == pytest.approx(10 / 20.0)
    assert doc["error_max_mm"] == pytest.approx(3.0) and doc["error_rms_mm"] == pytest.approx(3.0)
    for key in ("true_error_rms_mm", "true_error_p95_mm", "true_error_max_mm"):
        assert doc[key] == pytest.approx(1.5) and st[key] == pytest.approx(1.5)
    assert "true RMS error" in (tmp_path / "o" / "stats.md").read_text()
    # no simulated robot (true error NaN everywhere): null, not NaN, in stats.json
    doc = json.loads((d / "out" / "stats.json").read_text())
    assert doc["true_error_rms_mm"] is None and doc["approach_steps"] == 0


def test_report_cli(report_dir, tmp_path):
    from typer.testing import CliRunner

    from softnav.cli import app

    d, _st = report_dir
    cfg = Path(__file__).resolve().parents[2] / "configs" / "ci.yaml"
    res = CliRunner().invoke(
        app,
        ["report", str(cfg), "--sweep", str(d / "sweep.h5"), "--track", str(d / "track.h5"), "-o", str(tmp_path / "o")],
    )
    assert res.exit_code == 0, res.output
    assert "RMS 3.00 mm" in res.output and (tmp_path / "o" / "fig9_error.pdf").is_file()
    res = CliRunner().invoke(
        app,
        [
            "report",
            str(cfg),
            "--sweep",
            str(tmp_path / "none.h5"),
            "--track",
            str(d / "track.h5"),
            "-o",
            str(tmp_path / "o2"),
        ],
    )
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1 and "none.h5" in res.output
