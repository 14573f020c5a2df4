"""What the open-loop (feedforward) error is made of: the calibrated model's open-loop
figure-eight against the simulated robot with one part of the rig switched off at a time.

    python studies/open_loop_floor.py RESULTS [--out DIR]

RESULTS is a pipeline's results folder (``softnav run pipelines/ci.yaml`` or paper.yaml:
``calibrate/calibrated.yaml``, ``sweep.h5``, ``lookup.h5``, ``truth_sweep.h5``). Each
variant is the calibrated config with the change below, run as the pipeline's
``open_loop`` stage (fake clock, bit-reproducible) into DIR (default RESULTS/floor):

* ``hysteresis``: ``plant.hysteresis_kpa`` 0 (and nothing for the feedforward to invert:
  ``calibrate.hysteresis_kpa`` dropped);
* ``pump``: the pump's slew limit and piston rate x100 (``plant.slew_kpa_s``,
  ``max_piston_rate_mm3_s``): ideal pump dynamics;
* ``noise``: the tracker's noise 0 (``plant.position_noise_mm``, ``axis_noise_deg``): it
  enters the measured error only;
* ``registration``: the lab's tracker registration zeroed
  (``plant.deviations.registration_*``) and the calibrated registration carried into the
  new tracker frame exactly, ``(R', t') = R_r^T (R_c, t_c - t_r)``, with its lookup
  recomputed: what the calibration recovered stays, only the lab's error (which no probe
  of the robot can see) goes; it enters the true error;
* then the parts together.

Prints one row per variant (measured / true RMS, the report's statistics of the tracking
phase) and, last, one JSON object. The code is the checkout's (``PYTHONPATH``): run it
from an older checkout to measure that code's floor on the same results.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from softnav.config import RigDeviations, load_config
from softnav.stages import LOOKUP
from softnav.stages.base import RunContext
from softnav.stages.open_loop import OpenLoopStage
from softnav.stages.report import track_stats


def _hysteresis(d: dict) -> None:
    d["plant"]["hysteresis_kpa"] = 0.0
    d.get("calibrate", {}).pop("hysteresis_kpa", None)


def _pump(d: dict) -> None:
    d["plant"]["slew_kpa_s"] = 100 * d["plant"].get("slew_kpa_s", 250.0)
    d["plant"]["max_piston_rate_mm3_s"] = 100 * d["plant"].get("max_piston_rate_mm3_s", 500.0)


def _noise(d: dict) -> None:
    d["plant"]["position_noise_mm"] = 0.0
    d["plant"]["axis_noise_deg"] = 0.0


def _registration(d: dict) -> None:
    dev = d["plant"].get("deviations") or {}
    default = RigDeviations()
    rr = np.asarray(dev.get("registration_rotation_deg", default.registration_rotation_deg), float)
    tr = np.asarray(dev.get("registration_translation_mm", default.registration_translation_mm), float)
    dev["registration_rotation_deg"] = [0.0, 0.0, 0.0]
    dev["registration_translation_mm"] = [0.0, 0.0, 0.0]
    d["plant"]["deviations"] = dev
    Rr = Rotation.from_rotvec(rr, degrees=True)
    c = d.setdefault("calibrate", {})
    Rc = Rotation.from_rotvec(np.asarray(c.get("registration_rotation_deg", (0, 0, 0)), float), degrees=True)
    tc = np.asarray(c.get("registration_translation_mm", (0, 0, 0)), float)
    c["registration_rotation_deg"] = (Rr.inv() * Rc).as_rotvec(degrees=True).tolist()
    c["registration_translation_mm"] = Rr.inv().apply(tc - tr).tolist()


VARIANTS = {
    "none": [],
    "hysteresis": [_hysteresis],
    "pump": [_pump],
    "noise": [_noise],
    "registration": [_registration],
    "hysteresis+pump+noise": [_hysteresis, _pump, _noise],
    "all four": [_hysteresis, _pump, _noise, _registration],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    res, out = a.results, a.out or a.results / "floor"
    out.mkdir(parents=True, exist_ok=True)
    base = yaml.safe_load((res / "calibrate" / "calibrated.yaml").read_text())
    base.setdefault("track", {})["realtime"] = False
    table = {}
    for name, parts in VARIANTS.items():
        d = copy.deepcopy(base)
        for part in parts:
            part(d)
        slug = name.replace("+", "_").replace(" ", "_")
        path = out / f"{slug}.yaml"
        path.write_text(yaml.safe_dump(d, sort_keys=False))
        cfg = load_config(path)
        lookup = res / "lookup.h5"
        if _registration in parts:  # the model carried into the new tracker frame
            lookup = out / f"{slug}_lookup.h5"
            LOOKUP.run(cfg, {"sweep": res / "sweep.h5"}, lookup, RunContext(base_dir=out))
        track = out / f"{slug}.h5"
        inputs = {"lookup": lookup, "truth": res / "truth_sweep.h5"}
        OpenLoopStage().run(cfg, inputs, track, RunContext(base_dir=out, progress=False))
        st, _ = track_stats(track)
        table[name] = {"error_rms_mm": st["error_rms_mm"], "true_error_rms_mm": st["true_error_rms_mm"]}
        print(f"{name:24s} measured {st['error_rms_mm']:6.3f} mm   true {st['true_error_rms_mm']:6.3f} mm")
    print(json.dumps({"results": str(res), "variants": table}))


if __name__ == "__main__":
    main()
