"""Physics calibration against the paper's data-driven baseline, as a function of the
number of probe points (issue 13 item 4: "how many measurements does the FEM save?").

Probe data: the ci robot (or ``--config``) with known deviations
(``softnav.calibrate.synthetic.Truth``: shear modulus x 1.08, fibre modulus x 0.8, chamber
gains 1.04 / 0.97 / 0.991, a tracker registration of 1.5 / -2 / 2.5 deg and 3 / -2 /
1.5 mm, coil offset 2 mm, noise 0.05 mm / 0.05 deg / 0.02 kPa) at a Latin hypercube of
pressures; the test set is a second, independent hypercube of ``--test`` points. For each
training size n (the first n points of the training design) it fits

* ``physics``: ``softnav calibrate``'s least-squares fit (default free set: mu, relative
  gains, registration, coil offset; all n points fit, none held out) and predicts the test
  points with the calibrated FEM;
* ``lwr``: locally weighted regression pressure -> pose (softnav.calibrate.lwr, the batch
  limit of LWPR) on the n points alone;
* ``fem+lwr``: the same regression of the residual measured - nominal FEM prediction
  (residual learning on top of the nominal model, its registration the configured one);
* ``nominal``: the nominal FEM model with the registration fitted alone (rigid + coil).

Prints a table of the test-set tip position RMS (mm) and one JSON line. Run:
``python studies/calibration_vs_lwpr.py [--sizes 8 16 32 64] [--test 32]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from softnav.calibrate import synthetic
from softnav.calibrate.fit import ProbeSet, calibrate, probe_set, registration_only, rms_mm
from softnav.calibrate.forward import Forward, Prediction, predict_registered
from softnav.calibrate.lwr import LWR
from softnav.calibrate.params import Layout
from softnav.config import load_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _subset(d: ProbeSet, n: int) -> ProbeSet:
    return ProbeSet(d.pressure_kpa[:n], d.position_mm[:n], d.axis[:n], d.rows[:n], d.truth, None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "ci.yaml"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--test", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--yeoh-c20-ratio",
        type=float,
        default=None,
        help="truth robot Yeoh with C20 = ratio C10 (a law the Neo-Hookean model lacks)",
    )
    args = ap.parse_args()
    cfg = load_config(args.config)
    cfg = cfg.model_copy(update={"calibrate": cfg.calibrate.model_copy(update={"holdout_fraction": 0.0})})
    truth = synthetic.Truth(yeoh_c20_ratio=args.yeoh_c20_ratio)
    t0 = time.perf_counter()
    train = probe_set(cfg, synthetic.synthesize(cfg, truth, max(args.sizes), seed=args.seed))
    test = probe_set(cfg, synthetic.synthesize(cfg, truth, args.test, seed=args.seed + 100))
    t_data = time.perf_counter() - t0
    umax = cfg.robot.u_max_kpa
    L = Layout.from_config(cfg)
    nominal = Forward(cfg, np.vstack([train.pressure_kpa, test.pressure_kpa]))
    nom = nominal.evaluate(L.P(np.zeros(L.size)))
    ntr = len(train.pressure_kpa)
    nom_tr = (nom.position_mm[:ntr], nom.axis[:ntr], nom.centre_mm[:ntr], nom.axis_base[:ntr])
    nom_te = (nom.position_mm[ntr:], nom.axis[ntr:], nom.centre_mm[ntr:], nom.axis_base[ntr:])
    rows = []
    for n in args.sizes:
        d = _subset(train, n)
        row: dict = {"points": n}
        # nominal FEM + registration fitted alone
        pr = Prediction(nom_tr[0][:n], nom_tr[1][:n], nom_tr[2][:n], nom_tr[3][:n], np.ones(n, bool))
        q, _ = registration_only(pr, d, np.arange(n), np.arange(0))
        pos, _ = predict_registered(nom_te[2], nom_te[3], q)
        row["nominal_registered"] = rms_mm(pos, test.position_mm)
        # physics calibration (needs more points than free parameters)
        t = time.perf_counter()
        if n >= L.size:
            res = calibrate(cfg, d)
            fwd = Forward(cfg, test.pressure_kpa)
            row["physics"] = rms_mm(fwd.evaluate(res.P_final).position_mm, test.position_mm)
            row["physics_s"] = time.perf_counter() - t
        else:
            row["physics"] = None
        x = d.pressure_kpa / umax
        xt = test.pressure_kpa / umax
        y = np.hstack([d.position_mm, d.axis])
        lw = LWR.fit(x, y)
        row["lwr"] = rms_mm(lw.predict(xt)[:, :3], test.position_mm)
        row["lwr_bandwidth"] = lw.bandwidth
        yr = y - np.hstack([nom_tr[0][:n], nom_tr[1][:n]])
        lr = LWR.fit(x, yr)
        row["fem_lwr"] = rms_mm(nom_te[0] + lr.predict(xt)[:, :3], test.position_mm)
        row["fem_lwr_bandwidth"] = lr.bandwidth
        rows.append(row)
        print(json.dumps(row), flush=True)

    def f(v):
        return "   -   " if v is None else f"{v:7.3f}"

    print(f"\ntest-set tip position RMS (mm), {args.test} test points, config {cfg.name}")
    print("points | nominal+reg | physics | LWR alone | FEM+LWR")
    for r in rows:
        print(
            f"{r['points']:6d} | {f(r['nominal_registered'])}     | {f(r['physics'])} "
            f"| {f(r['lwr'])}   | {f(r['fem_lwr'])}"
        )
    load = os.getloadavg()
    print(
        json.dumps(
            {
                "benchmark": "calibration_vs_lwpr",
                "config": cfg.name,
                "test_points": args.test,
                "rows": rows,
                "data_seconds": t_data,
                "loadavg": load,
            }
        )
    )


if __name__ == "__main__":
    main()
