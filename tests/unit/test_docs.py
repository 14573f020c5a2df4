"""The README and docs/ against the files their figures come from, and against the code.

A figure quoted in a results table must be the committed result file's value at the
precision quoted (so a regenerated reference with other numbers fails here until the docs
follow); every relative link and every repository path named must exist; every dotted
``softnav.`` name must import; the ``--check`` tolerances quoted must be the code's.
Sections headed "History" are exempt from the name and path checks: they describe what was
removed.
"""

from __future__ import annotations

import csv
import importlib
import json
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("**/*.md"))
PAGES = [README, *DOCS]


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _without_history(text: str) -> str:
    """The text with every section whose heading contains "History" cut out."""
    out, skip_level = [], None
    for line in text.splitlines():
        m = re.match(r"(#+) ", line)
        if m:
            level = len(m.group(1))
            if skip_level is not None and level <= skip_level:
                skip_level = None
            if skip_level is None and "history" in line.lower():
                skip_level = level
        if skip_level is None:
            out.append(line)
    return "\n".join(out)


def _table_after(text: str, marker: str) -> list[list[str]]:
    """The rows (cells stripped) of the Markdown table right after ``<!-- marker -->``."""
    i = text.index(f"<!-- {marker} -->")
    rows = []
    for line in text[i:].splitlines()[1:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    assert len(rows) > 2, f"no table after <!-- {marker} -->"
    return rows[2:]  # header and rule left out


def _row(rows: list[list[str]], label: str) -> list[str]:
    found = [r for r in rows if r[0].startswith(label)]
    assert len(found) == 1, f"row {label!r}: {len(found)} matches"
    return found[0]


def _mm(cell: str) -> str:
    return cell.removesuffix(" mm").strip()


# --- links and paths -------------------------------------------------------------------

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_to_an_existing_file(page):
    missing = []
    for target in LINK.findall(_text(page)):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same page
        if not (page.parent / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"{page.name}: links to missing files {missing}"


REPO_PATH = re.compile(
    r"(?<![\w./-])((?:softnav|benchmarks|configs|pipelines|tests|firmware|docs|results/reference)"
    r"/[\w./-]*\w)"
)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_path_named_exists(page):
    text = _without_history(_text(page))
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("error:")]
    missing = sorted({p for p in REPO_PATH.findall("\n".join(lines)) if not (ROOT / p).exists()})
    assert not missing, f"{page.name}: names paths that do not exist: {missing}"


# --- names ------------------------------------------------------------------------------

DOTTED = re.compile(r"\bsoftnav(?:\.[A-Za-z_]\w*)+")


def _resolves(name: str) -> bool:
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_every_softnav_name_in_the_docs_imports():
    bad = {}
    for page in PAGES:
        for name in DOTTED.findall(_without_history(_text(page))):
            if name.rsplit(".", 1)[-1] in {"py", "h5", "yaml", "json", "md"}:
                continue  # a file name, checked as a path
            if not _resolves(name):
                bad.setdefault(name, []).append(page.name)
    assert not bad, f"names that do not exist: {bad}"


def test_readme_command_table_lists_only_real_commands():
    import typer.main

    from softnav.cli import app

    commands = set(typer.main.get_command(app).commands)
    table = [line for line in _text(README).splitlines() if line.startswith("| `softnav ")]
    named = {re.match(r"\| `softnav ([\w-]+)", line).group(1) for line in table}
    assert named, "no command table in the README"
    assert named <= commands, f"README names commands the CLI lacks: {named - commands}"
    assert commands <= named, f"commands missing from the README table: {commands - named}"


# --- the reference's shape --------------------------------------------------------------


def test_readme_is_short_and_docs_carry_no_lab_notebook():
    assert len(_text(README).splitlines()) <= 250
    notebook = re.compile(r"\b[Ss]essions? [1-9]\d*\b|\bload (?:average )?[~\d]|\b\d\d:\d\d(?:-\d\d:\d\d)? UTC\b")
    hits = [(p.name, m.group(0)) for p in PAGES for m in notebook.finditer(_text(p))]
    assert not hits, f"session numbers, load averages or clock times in the docs: {hits}"


# --- figures against the files they come from ---------------------------------------------

RUNS = {
    "closed loop, calibrated model": "closed_loop_calibrated",
    "open loop, calibrated model": "open_loop_calibrated",
    "closed loop, nominal model": "closed_loop_nominal",
    "open loop, nominal model": "open_loop_nominal",
}
COLUMNS = ["error_rms_mm", "error_p95_mm", "error_max_mm", "true_error_rms_mm", "true_error_max_mm"]


@pytest.mark.parametrize("reference", ["paper", "ci"])
def test_readme_results_tables_are_the_committed_stats(reference):
    source = f"results/reference/{reference}/report/stats.json"
    stats = json.loads((ROOT / source).read_text())
    rows = _table_after(_text(README), f"stats: {source}")
    for label, run in RUNS.items():
        cells = _row(rows, label)[1:]
        quoted = [_mm(c) for c in cells]
        assert quoted == [f"{stats[run][c]:.2f}" for c in COLUMNS], f"README {reference}: {label}"
    # the main run is the calibrated closed loop, the statistics `--check` compares
    assert stats["error_rms_mm"] == stats["closed_loop_calibrated"]["error_rms_mm"]


def test_readme_prose_figures_are_the_committed_stats():
    text = " ".join(_text(README).split())
    paper = json.loads((ROOT / "results/reference/paper/report/stats.json").read_text())
    cal = paper["calibration"]
    band = cal["parameters"]["hysteresis_band_kpa"]
    rms = cal["prediction_rms_mm"]
    assert f"from {rms['held_out_before']:.2f} to {rms['held_out_after']:.2f} mm" in text
    assert f"{band['value']:.3f} +- {band['std']:.3f} kPa" in text
    assert f"(here {paper['error_std_mm']:.2f} mm)" in text
    assert f"(here {100 * paper['within_10mm_fraction']:.0f} %)" in text
    scaled = json.loads((ROOT / "results/reference/paper_scaled/report/stats.json").read_text())
    assert (
        f"RMS {scaled['error_rms_mm']:.2f} mm, true RMS {scaled['true_error_rms_mm']:.2f} mm, "
        f"true max {scaled['true_error_max_mm']:.2f} mm" in text
    )


def test_calibration_table_is_the_committed_stats():
    ci = json.loads((ROOT / "results/reference/ci/report/stats.json").read_text())
    paper = json.loads((ROOT / "results/reference/paper/report/stats.json").read_text())
    text = _text(ROOT / "docs/calibration.md")
    rows = _table_after(
        text, "calibration: results/reference/ci/report/stats.json results/reference/paper/report/stats.json"
    )

    def calibrated(stats):
        c = stats["calibration"]
        band = c["parameters"]["hysteresis_band_kpa"]
        return {
            "held-out tip prediction RMS": (
                f"{c['prediction_rms_mm']['held_out_before']:.2f} mm",
                f"{c['prediction_rms_mm']['held_out_after']:.3g} mm",
            ),
            "fit-point prediction RMS": (
                f"{c['prediction_rms_mm']['fit_before']:.2f} mm",
                f"{c['prediction_rms_mm']['fit_after']:.3g} mm",
            ),
            "small-strain shear modulus": (
                f"{c['parameters']['shear_modulus_mpa']['initial']:.3f}",
                f"{c['parameters']['shear_modulus_mpa']['value']:.4f}",
            ),
            "registration rotation error": ("", f"{c['registration_error']['rotation_error_deg']:.2f} deg"),
            "registration translation error": ("", f"{c['registration_error']['translation_error_mm']:.2f} mm"),
            "coil offset error": ("", f"{c['registration_error']['coil_offset_error_mm']:.2f} mm"),
            "play band": ("", f"{band['value']:.3f} +- {band['std']:.3f} kPa"),
            "open loop, RMS measured / true": tuple(
                f"{stats[run]['error_rms_mm']:.2f} / {stats[run]['true_error_rms_mm']:.2f} mm"
                for run in ("open_loop_nominal", "open_loop_calibrated")
            ),
            "closed loop, RMS measured / true": tuple(
                f"{stats[run]['error_rms_mm']:.2f} / {stats[run]['true_error_rms_mm']:.2f} mm"
                for run in ("closed_loop_nominal", "closed_loop_calibrated")
            ),
        }

    expected_ci, expected_paper = calibrated(ci), calibrated(paper)
    for label in expected_ci:
        cells = _row(rows, label)[1:]
        assert tuple(cells) == expected_ci[label] + expected_paper[label], f"calibration.md: {label}"


def _study(path: str) -> list[dict]:
    with (ROOT / path).open(newline="") as f:
        return list(csv.DictReader(f))


def test_samples_vs_error_table_is_the_committed_study():
    source = "results/reference/studies/samples_vs_error/study.csv"
    rows = _table_after(_text(ROOT / "docs/controller.md"), f"study: {source}")
    by = {(int(r["sweep.points_per_axis"]), r["controller.jacobian"]): r for r in _study(source)}
    for label, jacobian in (("RMS / max error, fitted Jacobian", "fitted"), ("RMS / max error, exact", "analytic")):
        cells = _row(rows, label)[1:]
        expected = [
            f"{float(by[n, jacobian]['error_rms_mm']):.2f} / {float(by[n, jacobian]['error_max_mm']):.1f} mm"
            for n in (5, 9, 17, 31)
        ]
        assert cells == expected, f"controller.md: {label}"


def test_mismatch_table_is_the_committed_study():
    source = "results/reference/studies/mismatch/study.csv"
    rows = _table_after(_text(ROOT / "docs/track.md"), f"study: {source}")
    study = _study(source)

    def cell(scale, noisy):
        hits = [
            r
            for r in study
            if float(r["plant.shear_modulus_scale"]) == scale and (float(r["plant.axis_noise_deg"]) > 0) == noisy
        ]
        if not hits:
            return ""
        (r,) = hits
        return f"{float(r['error_rms_mm']):.2f} / {float(r['error_max_mm']):.1f} mm"

    scales = (1.0, 1.05, 1.1, 1.2, 1.3)
    assert _row(rows, "RMS / max error, tracker noise")[1:] == [cell(s, True) for s in scales]
    assert _row(rows, "RMS / max error, no tracker noise")[1:] == [cell(s, False) for s in scales]


def test_check_tolerances_quoted_are_the_codes():
    from softnav.report.stats import REFERENCE_TOLERANCES

    rows = _table_after(_text(ROOT / "docs/pipelines.md"), "tolerances: softnav.report.stats.REFERENCE_TOLERANCES")
    quoted = {r[0].strip("`"): (float(r[1]), float(r[2])) for r in rows}
    assert quoted == {k: (float(a), float(b)) for k, (a, b) in REFERENCE_TOLERANCES.items()}


def test_readme_tick_table_is_the_committed_benchmark():
    source = "results/reference/benchmarks/tick_flood.json"
    bench = json.loads((ROOT / source).read_text())
    rows = _table_after(_text(README), f"bench: {source}")
    for label, key in (("1 MB of junk", "junk"), ("50k refused frames", "refused")):
        for stat, what in (("gap", "largest gap"), ("p999", "99.9th percentile")):
            cells = _row(rows, f"{label}: {what}")[1:]
            variants = ("own_process", "own_thread", "inline")
            assert cells == [f"{bench[key][f'{stat}_{v}_ms']:.1f} ms" for v in variants], (label, what)


def test_load_estimate_table_is_the_committed_benchmark():
    source = "results/reference/benchmarks/load_estimate.json"
    runs = json.loads((ROOT / source).read_text())["runs"]
    rows = _table_after(_text(ROOT / "docs/controller.md"), f"bench: {source}")
    for label, key in (
        ("the model's own FEM sweep", "calibrated"),
        ("the same, the band not modelled", "no_band"),
        ("the ci plant, 10 %", "stiffer"),
        ("the calibrated model, axial", "axial"),
    ):
        r = runs[key]
        expected = [
            f"{r['before_rms_mn']:.2f} mN",
            f"{r['after_error_rms_mn']:.2f} mN",
            f"{r['tracking_rms_mm']:.2f} mm",
        ]
        assert _row(rows, label)[1:] == expected, label


def test_probe_design_table_is_the_committed_study():
    source = "results/reference/studies/probe_design/summary.json"
    designs = json.loads((ROOT / source).read_text())["designs"]
    rows = _table_after(_text(ROOT / "docs/calibration.md"), f"study: {source}")
    for name, r in designs.items():
        s = r["std"]
        expected = [
            f"{r['test_rms_mm']:.3f} mm",
            f"{s['shear_modulus_mpa']:.4f} MPa",
            f"{max(s[f'gain_{k}'] for k in (1, 2, 3)):.4f}",
            f"{max(s[f'offset_{k}_kpa'] for k in (1, 2, 3)):.2f} kPa",
            f"{s['rotation_x_deg']:.2f} / {s['rotation_y_deg']:.2f} deg",
            f"{s['translation_x_mm']:.2f} / {s['translation_y_mm']:.2f} mm",
            f"{r['rotation_error_deg']:.2f} deg",
        ]
        assert _row(rows, name)[1:] == expected, name


def _interaction_cells(r: dict) -> list[str]:
    """A row of the interaction tables from its study.csv row."""

    def force(v: str) -> str:
        return "-" if v in ("", "nan") or math.isnan(float(v)) else f"{1000 * float(v):.1f} mN"

    status = r["status"]
    return [
        f"{float(r['plant.tip_load.mass_g']):g} g",
        "on" if r["controller.load_estimation"] == "True" else "off",
        f"{1000 * float(r['controller.max_contact_force_n']):g} mN",
        "completed" if status == "ok" else status.removeprefix("stopped: "),
        f"{float(r['true_error_rms_mm']):.2f} mm",
        force(r["force_error_rms_n"]),
        force(r["contact_force_max_n"]),
        f"{100 * float(r['contact_fraction']):.0f} %",
    ]


@pytest.mark.parametrize("page", ["README.md", "docs/track.md"])
def test_interaction_tables_are_the_committed_study(page):
    source = "results/reference/studies/interaction/study.csv"
    rows = _table_after(_text(ROOT / page), f"study: {source}")
    study = {r["variant"].split("_", 1)[1]: r for r in _study(source)}
    for row in rows:
        label = row[0].strip("`")
        assert label in study, f"{page}: no variant {label!r} in {source}"
        assert row[1:] == _interaction_cells(study[label]), f"{page}: {label}"
