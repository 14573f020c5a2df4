"""Tracking-error statistics: pure functions of arrays (no files, no plotting).

The paper (Section V, Fig. 9) reports that "most of the error ... is within the range of
+-10 mm, and the standard deviation of the error is below 6 mm" on a 30 cm sphere.
:data:`PAPER_REPORTED` holds exactly those two statements; it gives no mean, RMS or maximum.
"""

from __future__ import annotations

import numpy as np

from softnav.io.schema import HOLDOUT_ATTRS

#: the paper's +-10 mm band (Fig. 9)
BAND_MM = 10.0

#: statistic -> (relation, value, wording) as the paper states it; only what it gives
PAPER_REPORTED = {
    "error_std_mm": ("<", 6.0, "standard deviation of the error below 6 mm"),
    "within_10mm_fraction": (">", 0.5, "most of the error within +-10 mm"),
}

STAT_KEYS = (
    "error_mean_mm",
    "error_std_mm",
    "error_rms_mm",
    "error_p95_mm",
    "error_max_mm",
    "within_10mm_fraction",
    "n_steps",
    "duration_s",
)

#: the noise-free pointing error of a simulated robot (stats.json, stats.md); None with --port
TRUE_KEYS = ("true_error_rms_mm", "true_error_p95_mm", "true_error_max_mm")


def error_stats(error_mm, time_s=None, band_mm: float = BAND_MM) -> dict:
    """Statistics of an absolute tracking error series.

    Parameters
    ----------
    error_mm : (T,) float
        Distance between the pointing position and the target, mm (non-negative).
        Non-finite entries (steps without a measurement) are left out and counted in
        ``n_invalid``.
    time_s : (T,) float, optional
        Sample times; ``duration_s`` is ``time_s[-1] - time_s[0]`` (0 when absent).
    band_mm : float
        Half-width of the accepted band for ``within_10mm_fraction`` (``|e| <= band``).

    Returns
    -------
    dict with ``error_mean_mm``, ``error_std_mm`` (population, ddof=0), ``error_rms_mm``,
    ``error_p95_mm`` (linear interpolation), ``error_max_mm``, ``within_10mm_fraction``,
    ``n_steps`` (valid samples), ``n_invalid``, ``duration_s``.
    """
    e = np.asarray(error_mm, dtype=float)
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"error_mm: expected a non-empty (T,) array, got shape {e.shape}")
    ok = np.isfinite(e)
    if not ok.any():
        raise ValueError("error_mm: no finite samples")
    if (e[ok] < 0).any():
        raise ValueError("error_mm: expected absolute (non-negative) errors")
    v = e[ok]
    duration = 0.0
    if time_s is not None:
        t = np.asarray(time_s, dtype=float)
        if t.shape != e.shape:
            raise ValueError(f"time_s: expected shape {e.shape}, got {t.shape}")
        duration = float(t[-1] - t[0])
    return {
        "error_mean_mm": float(v.mean()),
        "error_std_mm": float(v.std()),
        "error_rms_mm": float(np.sqrt(np.mean(v**2))),
        "error_p95_mm": float(np.percentile(v, 95)),
        "error_max_mm": float(v.max()),
        "within_10mm_fraction": float(np.mean(np.abs(v) <= band_mm)),
        "n_steps": int(v.size),
        "n_invalid": int(e.size - v.size),
        "duration_s": duration,
    }


def true_error_stats(true_error_mm) -> dict:
    """RMS, 95th percentile and maximum of the noise-free pointing error (mm) where the robot
    is simulated: ``true_error_rms_mm``, ``true_error_p95_mm``, ``true_error_max_mm``; None
    for each when no entry is finite (a real robot, ``--port``)."""
    e = np.asarray(true_error_mm, dtype=float)
    v = e[np.isfinite(e)]
    if not v.size:
        return {"true_error_rms_mm": None, "true_error_p95_mm": None, "true_error_max_mm": None}
    return {
        "true_error_rms_mm": float(np.sqrt(np.mean(v**2))),
        "true_error_p95_mm": float(np.percentile(v, 95)),
        "true_error_max_mm": float(v.max()),
    }


#: the runs of one path ``report`` sets side by side (stats.json keys, issue 13)
RUN_KEYS = ("closed_loop_nominal", "open_loop_nominal", "closed_loop_calibrated", "open_loop_calibrated")
RUN_LABELS = {
    "closed_loop_nominal": "closed loop, nominal model",
    "open_loop_nominal": "open loop, nominal model",
    "closed_loop_calibrated": "closed loop, calibrated model",
    "open_loop_calibrated": "open loop, calibrated model",
    "closed_loop": "closed loop",
    "open_loop": "open loop",
}
#: the statistics of each run in that table
RUN_STATS = (
    "error_rms_mm",
    "error_p95_mm",
    "error_max_mm",
    "true_error_rms_mm",
    "true_error_p95_mm",
    "true_error_max_mm",
)


def runs_markdown(runs: dict) -> str:
    """A Markdown table of {run key: statistics} (the RUN_STATS of each)."""
    head = "| run | RMS (mm) | p95 (mm) | max (mm) | true RMS (mm) | true p95 (mm) | true max (mm) |"
    rows = [head, "|---|---:|---:|---:|---:|---:|---:|"]
    for key, st in runs.items():
        cells = ["-" if st.get(k) is None else f"{st[k]:.3f}" for k in RUN_STATS]
        rows.append(f"| {RUN_LABELS.get(key, key)} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def paper_comparison(stats: dict) -> dict:
    """For each statistic the paper reports: its claim and whether ours meets it."""
    out = {}
    for key, (rel, value, text) in PAPER_REPORTED.items():
        ours = stats[key]
        meets = ours < value if rel == "<" else ours > value
        out[key] = {"paper": f"{rel} {value:g}", "paper_text": text, "ours": ours, "meets": bool(meets)}
    return out


_LABELS = {
    "error_mean_mm": "mean error (mm)",
    "error_std_mm": "standard deviation (mm)",
    "error_rms_mm": "RMS error (mm)",
    "error_p95_mm": "95th percentile (mm)",
    "error_max_mm": "maximum error (mm)",
    "within_10mm_fraction": "fraction within +-10 mm",
    "n_steps": "steps",
    "duration_s": "duration (s)",
    "true_error_rms_mm": "true RMS error, simulated robot (mm)",
    "true_error_p95_mm": "true 95th percentile (mm)",
    "true_error_max_mm": "true maximum error (mm)",
}


def _fmt(v) -> str:
    return str(v) if isinstance(v, int) else f"{v:.3f}"


def stats_markdown(stats: dict, title: str = "") -> str:
    """A Markdown table of ``stats`` with the paper's reported values beside ours."""
    rows = [f"# {title}\n" if title else "", "| statistic | softnav | paper |", "|---|---:|---:|"]
    for key in STAT_KEYS:
        paper = PAPER_REPORTED.get(key)
        cell = f"{paper[0]} {paper[1]:g}" if paper else "not reported"
        rows.append(f"| {_LABELS[key]} | {_fmt(stats[key])} | {cell} |")
    for key in TRUE_KEYS:
        if stats.get(key) is not None:
            rows.append(f"| {_LABELS[key]} | {_fmt(stats[key])} | not reported |")
    if stats.get("approach_steps"):
        rows.append(f"| approach steps (not counted) | {stats['approach_steps']} | - |")
    rows.append("")
    rows.append(
        "Paper (Section V): most of the error within +-10 mm; standard deviation below 6 mm "
        "(30 cm sphere, physical robot). It reports no mean, RMS, percentile or maximum."
    )
    return "\n".join(r for r in rows if r is not None) + "\n"


#: tolerances of a re-run against a committed reference: statistic -> (absolute, relative);
#: a value passes when |ours - ref| <= absolute + relative * |ref|. The loop is seeded, so a
#: re-run differs only by timing (the real-time loop on a shared machine) and, between
#: machines, by round-off (BLAS, solver versions) that a closed loop amplifies.
#: Measured spread (12 runs of the ci track + report stages on one set of ci tables, shared
#: 2-core machine, 2026-12-16; relative standard deviation / full range): mean 0.47 % / 1.6 %,
#: std 0.50 % / 1.4 %, RMS 0.34 % / 1.1 %, p95 0.63 % / 2.2 %, max 0.49 % / 1.5 %, true RMS
#: 1.2 % / 4.3 %, true p95 1.1 % / 4.3 %, true max 0.83 % / 2.6 %.
#: The rules are relative (the reference is regenerated whenever the model changes): RMS and
#: mean within 8 % (about 20 standard deviations, 7 times the range; a 20 % regression is
#: caught), the wider-spread statistics within 10-15 %.
REFERENCE_TOLERANCES = {
    "error_mean_mm": (0.0, 0.08),
    "error_std_mm": (0.0, 0.10),
    "error_rms_mm": (0.0, 0.08),
    "error_p95_mm": (0.0, 0.10),
    "error_max_mm": (0.0, 0.15),
    "within_10mm_fraction": (0.02, 0.0),
    "true_error_rms_mm": (0.0, 0.10),
    "true_error_p95_mm": (0.0, 0.12),
    "true_error_max_mm": (0.0, 0.15),
}


def compare_stats(ours: dict, reference: dict, tolerances: dict = REFERENCE_TOLERANCES) -> list[str]:
    """One line per statistic outside its tolerance (empty list: all within)."""
    bad = []
    for key, (abs_tol, rel_tol) in tolerances.items():
        if reference.get(key) is None:  # absent, or null (no simulated robot)
            continue
        ref = float(reference[key])
        got = float("nan") if ours.get(key) is None else float(ours[key])
        lim = abs_tol + rel_tol * abs(ref)
        if not abs(got - ref) <= lim:
            bad.append(f"{key} = {got:.4g}, reference {ref:.4g} (tolerance +-{lim:.3g})")
    return bad


def table_error(attrs: dict) -> dict | None:
    """The table's held-out error of a sweep's attributes (stats.json ``table_error``), or
    None when the sweep holds none (``sweep.holdout_points: 0``)."""
    if "holdout_position_max_mm" not in attrs or not attrs.get("holdout_points"):
        return None
    return {k: (int(attrs[k]) if k in HOLDOUT_ATTRS[:2] else float(attrs[k])) for k in HOLDOUT_ATTRS}


def table_error_line(t: dict) -> str:
    """One line: max and RMS of the held-out position and axis errors, and the point count."""
    return (
        f"table held-out error max {t['holdout_position_max_mm']:.3f} mm / {t['holdout_axis_max_deg']:.3f} deg, "
        f"RMS {t['holdout_position_rms_mm']:.3f} mm / {t['holdout_axis_rms_deg']:.3f} deg "
        f"({t['holdout_converged']} of {t['holdout_points']} points)"
    )


def table_error_markdown(t: dict) -> str:
    """The stats.md section of the table's held-out error."""
    lines = [
        "",
        f"## Table error at the sweep's held-out pressures ({t['holdout_converged']} of {t['holdout_points']})",
        "",
        "| | max | RMS |",
        "|---|---:|---:|",
        f"| tip position (mm) | {t['holdout_position_max_mm']:.4f} | {t['holdout_position_rms_mm']:.4f} |",
        f"| tip axis (deg) | {t['holdout_axis_max_deg']:.4f} | {t['holdout_axis_rms_deg']:.4f} |",
    ]
    return "\n".join(lines) + "\n"


#: the columns of :func:`load_stats`
LOAD_STATS = (
    "force_error_rms_n",
    "true_tip_force_max_n",
    "contact_force_max_n",
    "contact_fraction",
    "contact_detected_fraction",
)


def load_stats(steps: dict) -> dict:
    """Statistics of a run with loads from its track.h5 rows (``steps``: TRACK_FIELDS and
    the TRACK_LOAD_FIELDS it logged); NaN for what the run did not log.

    ``force_error_rms_n``: RMS of |estimate - true|, the true force being the tip load plus
    the wall's resultant, across the measured tip axis (the estimator's component, see
    :mod:`softnav.control.load_estimate`); ``true_tip_force_max_n`` and
    ``contact_force_max_n``: the largest true tip load and wall force (N);
    ``contact_fraction``: the steps with a wall force; ``contact_detected_fraction``: the
    steps the estimate reported a contact."""
    nan = float("nan")
    out = dict.fromkeys(LOAD_STATS, nan)
    tip, wall = steps.get("true_tip_force_n"), steps.get("true_contact_force_n")
    true = None
    if tip is not None:
        true = np.asarray(tip, float)
        out["true_tip_force_max_n"] = float(np.linalg.norm(true, axis=1).max())
    if wall is not None:
        w = np.linalg.norm(np.asarray(wall, float), axis=1)
        out["contact_force_max_n"] = float(w.max())
        out["contact_fraction"] = float(np.mean(w > 0))
        true = np.asarray(wall, float) if true is None else true + np.asarray(wall, float)
    est = steps.get("force_estimate_n")
    if est is not None:
        out["contact_detected_fraction"] = float(np.mean(np.asarray(steps["contact_detected"], bool)))
        if true is not None:
            a = np.asarray(steps["tip_axis"], float)
            a = a / np.linalg.norm(a, axis=1, keepdims=True)
            lateral = true - np.sum(true * a, axis=1, keepdims=True) * a
            out["force_error_rms_n"] = float(np.sqrt(np.mean(np.sum((np.asarray(est) - lateral) ** 2, axis=1))))
    return out
