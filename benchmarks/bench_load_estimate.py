"""The online tip-force estimate on the ci loop against the simulated robot's true load.

    python benchmarks/bench_load_estimate.py [--work DIR]

The ci figure-eight (two loops at 50 Hz, fake clock) with ``controller.load_estimation``
and a 20 mN lateral tip force from t = 3 s (``plant.tip_load``), four runs on the ci
model's own table (its FEM sweep with the exact tip compliance, run into ``--work``,
default a temporary folder; an existing file is reused):

* ``calibrated``: the simulated robot is the model's own FEM sweep and the model carries
  the body's play band the ci calibration fitted (``calibrate.hysteresis_kpa``, read from
  results/reference/ci/report/stats.json: 0.477 kPa against the rig's 0.5), a calibrated
  model;
* ``no_band``: the same without the play band (the estimator reads the model at the
  measured pressures): the cause switched off;
* ``stiffer``: the ci plant, its body 10 % stiffer (``plant.shear_modulus_scale`` 1.1, an
  uncalibrated model, no band);
* ``axial`` (the baseline, measured in the same run): the calibrated case with the filter
  carrying the force along the tip axis as well (a 10 mN prior on every component, the
  random walk across the axis only, no projection), the design softnav.control.load_estimate
  rejects.

Per run: the estimate's RMS before the load, its error RMS from 1 s after the onset, and
the measured tracking RMS; the ratio of the baseline's error to the shipped filter's.
Prints a table and writes results/reference/benchmarks/load_estimate.json (docs/controller.md,
"Load estimation").
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "reference" / "benchmarks" / "load_estimate.json"
CI_STATS = ROOT / "results" / "reference" / "ci" / "report" / "stats.json"


def calibrated_band_kpa() -> float:
    """The play band (kPa) the ci reference calibration fitted."""
    stats = json.loads(CI_STATS.read_text())
    return float(stats["calibration"]["parameters"]["hysteresis_band_kpa"]["value"])


def axial_step(self, u, position_mm, axis, dt):
    """LoadEstimator.step carrying the axial component (the rejected design, the baseline)."""
    from softnav.control.load_estimate import FORCE_RATE_N_SQRT_S, PRIOR_N, ForceEstimate

    q = self.body_pressure(np.asarray(u, float))
    x0, n0 = self.model(q)
    C, D = self.compliance(q)
    H = np.vstack([C, D])
    a = n0 / np.linalg.norm(n0)
    lateral = np.eye(3) - np.outer(a, a)
    if not getattr(self, "_carries_axial", False):
        self._carries_axial, self.P = True, PRIOR_N**2 * np.eye(3)
    self.P = self.P + FORCE_RATE_N_SQRT_S**2 * max(float(dt), 0.0) * lateral
    z = np.concatenate([np.asarray(position_mm, float) - x0, np.asarray(axis, float) - n0])
    nu = z - H @ self.f
    S = H @ self.P @ H.T + self.R
    K = np.linalg.solve(S, H @ self.P).T
    self.f = self.f + K @ nu
    IKH = np.eye(3) - K @ H
    self.P = IKH @ self.P @ IKH.T + K @ self.R @ K.T
    return ForceEstimate(self.f.copy(), self.P.copy(), nu)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))


def run(work: Path, name: str, sweep: Path, lookup: Path) -> dict:
    import softnav.control.load_estimate as le
    from softnav.config import Config, load_config
    from softnav.io import schema
    from softnav.stages import TRACK
    from softnav.stages.base import RunContext

    d = load_config(ROOT / "configs" / "ci.yaml").model_dump()
    d["controller"]["load_estimation"] = True
    d["plant"]["tip_load"] = {"force_n": [0.0, 0.02, 0.0], "start_s": 3.0}
    d["trajectory"]["loops"] = 2
    d["track"]["realtime"] = False
    if name in ("calibrated", "axial"):
        d["calibrate"] = dict(d.get("calibrate", {}), hysteresis_kpa=calibrated_band_kpa())
    cfg = Config.model_validate(d)
    out = work / f"track_{name}.h5"
    inputs = {"lookup": lookup} if name == "stiffer" else {"lookup": lookup, "truth": sweep}
    shipped = le.LoadEstimator.step
    if name == "axial":
        le.LoadEstimator.step = axial_step
    try:
        info = TRACK.run(cfg, inputs, out, RunContext(progress=False))
    finally:
        le.LoadEstimator.step = shipped
    s = schema.read_track(out).steps
    t, est, true = s["time_s"], s["force_estimate_n"], s["true_tip_force_n"]
    on = t[np.flatnonzero(np.any(true != 0.0, axis=1))[0]]
    before, after = t < on, t > on + 1.0
    tracking = np.array([st != "approach" for st in s["status"]])
    err = s["error_mm"][tracking][10:]
    return {
        "status": info.status,
        "before_rms_mn": 1e3 * rms(est[before]),
        "after_error_rms_mn": 1e3 * rms(est[after] - true[after]),
        "tracking_rms_mm": float(np.sqrt(np.mean(err**2))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="folder for the sweep, lookup and runs")
    a = ap.parse_args()
    from softnav.config import load_config
    from softnav.stages import LOOKUP, SWEEP
    from softnav.stages.base import RunContext

    work = a.work or Path(tempfile.mkdtemp(prefix="bench_load_"))
    work.mkdir(parents=True, exist_ok=True)
    cfg = load_config(ROOT / "configs" / "ci.yaml")
    sweep, lookup = work / "sweep.h5", work / "lookup.h5"
    SWEEP.run(cfg, {}, sweep, RunContext(workers=2, resume=True, progress=False))
    LOOKUP.run(cfg, {"sweep": sweep}, lookup, RunContext(progress=False))
    rows = {name: run(work, name, sweep, lookup) for name in ("calibrated", "no_band", "stiffer", "axial")}
    print(f"{'simulated robot':12} {'before mN':>10} {'after mN':>10} {'tracking mm':>12}")
    for name, r in rows.items():
        print(f"{name:12} {r['before_rms_mn']:10.2f} {r['after_error_rms_mn']:10.2f} {r['tracking_rms_mm']:12.2f}")
    ratio = rows["axial"]["after_error_rms_mn"] / rows["calibrated"]["after_error_rms_mn"]
    print(f"baseline (axial carried) / shipped, error after the load: {ratio:.2f}x")
    result = {"runs": rows, "ratio_axial_after": ratio, "clock": "fake"}
    OUT.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
