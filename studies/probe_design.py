"""The probe's design against one chosen for identifiability, at the same number of points.

    python studies/probe_design.py CONFIG TRUTH_SWEEP OUT [--candidates 256] [--test 32]

Probes the simulated robot of CONFIG (its truth sweep TRUTH_SWEEP, fake clock) three
times: with the shipped design (probe.points of a scrambled Sobol sequence), with a
greedy D-optimal selection of as many points from a Sobol candidate set (seed 1), chosen
from the nominal model's weighted pose sensitivities to the calibration's free
parameters (each step adds the candidate that most increases log det of the information
matrix, the matrix determinant lemma), and with an independent test design (Sobol seed
7, ``--test`` points). Both calibration probes are calibrated (softnav.calibrate.fit) and
their models predict the test probe's measured tip positions. Prints one table and one
JSON line, and writes OUT/summary.json (the figures of docs/calibration.md, "The probe's
design": results/reference/studies/probe_design/summary.json).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def candidates(n: int, ceiling: float, m: int, seed: int) -> np.ndarray:
    from scipy.stats import qmc

    unit = qmc.Sobol(d=n, scramble=True, seed=seed).random_base2(math.ceil(math.log2(m)))
    return unit * ceiling


def d_optimal(J: np.ndarray, k: int, ridge: float = 1e-6) -> np.ndarray:
    """Greedy D-optimal choice of k of the candidates' (M, 6, n) weighted Jacobians."""
    n = J.shape[2]
    Minfo = ridge * np.eye(n)
    chosen: list[int] = []
    for _ in range(k):
        Minv = np.linalg.inv(Minfo)
        gain = np.array([np.linalg.slogdet(np.eye(6) + Ji @ Minv @ Ji.T)[1] for Ji in J])
        gain[chosen] = -np.inf
        i = int(np.argmax(gain))
        chosen.append(i)
        Minfo = Minfo + J[i].T @ J[i]
    return np.array(chosen)


def probe(cfg, truth: Path, out: Path, design: np.ndarray | None):
    """Run the probe stage with ``design`` in place of the Sobol design (None: the shipped one)."""
    import softnav.control.probe as cp
    from softnav.stages import PROBE
    from softnav.stages.base import RunContext

    shipped = cp.probe_design
    if design is not None:
        cp.probe_design = lambda n, u, p: design
    try:
        PROBE.run(cfg, {"truth": truth}, out, RunContext(progress=False))
    finally:
        cp.probe_design = shipped
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("truth")
    ap.add_argument("out")
    ap.add_argument("--candidates", type=int, default=256)
    ap.add_argument("--test", type=int, default=32)
    a = ap.parse_args()
    from softnav.calibrate.fit import calibrate, probe_set, rms_mm
    from softnav.calibrate.forward import Forward
    from softnav.calibrate.output import calibration_json
    from softnav.calibrate.params import Layout
    from softnav.config import load_config, pressure_ceiling_kpa
    from softnav.io.schema import read_probe

    cfg = load_config(a.config)
    out, truth = Path(a.out), Path(a.truth)
    out.mkdir(parents=True, exist_ok=True)
    n, ceiling, k = cfg.robot.geometry.n_chambers, pressure_ceiling_kpa(cfg), cfg.probe.points
    C = candidates(n, ceiling, a.candidates, seed=1)
    L = Layout.from_config(cfg)
    x0 = np.zeros(L.size)
    sens = Forward(cfg, C).evaluate(L.P(x0), L.dP_dx(x0), np.arange(len(C)))
    sp, sa = cfg.calibrate.position_sigma_mm, cfg.calibrate.axis_sigma_deg * math.pi / 180
    J = np.concatenate([sens.dpos / sp, sens.daxis / sa], axis=1)  # (M, 6, n)
    designs = {"sobol": None, "d_optimal": C[d_optimal(J, 2 ** math.ceil(math.log2(k)))]}
    test_path = probe(cfg, truth, out / "test.h5", candidates(n, ceiling, a.test, seed=7))
    test = probe_set(cfg, read_probe(test_path), test_path)
    rows = {}
    for name, design in designs.items():
        path = probe(cfg, truth, out / f"{name}.h5", design)
        data = probe_set(cfg, read_probe(path), path)
        res = calibrate(cfg, data)
        js = calibration_json(res, data, str(path))
        (out / f"{name}.json").write_text(json.dumps(js, indent=1))
        pred = Forward(cfg, test.pressure_kpa).evaluate(res.P_final)
        par = js["parameters"]
        rows[name] = {
            "test_rms_mm": rms_mm(pred.position_mm, test.position_mm),
            "held_out_mm": js["prediction_rms_mm"]["held_out_after"],
            "std": {p: v["std"] for p, v in par.items() if v.get("std") is not None},
            "error": {p: v.get("error") for p, v in par.items()},
            "rotation_error_deg": js["registration"].get("rotation_error_deg"),
        }
    print(f"{'design':10} {'test RMS mm':>12} {'held-out mm':>12} {'mu std':>10} {'rot x std':>10} {'rot err':>8}")
    for name, r in rows.items():
        print(
            f"{name:10} {r['test_rms_mm']:12.3f} {r['held_out_mm']:12.3f} {r['std'].get('shear_modulus_mpa', 0):10.2e}"
            f" {r['std'].get('rotation_x_deg', 0):10.3f} {r['rotation_error_deg'] or 0:8.3f}"
        )
    summary = {"config": a.config, "candidates": a.candidates, "test_points": a.test, "designs": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
