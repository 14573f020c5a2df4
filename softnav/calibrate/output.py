"""What ``softnav calibrate`` writes: calibration.json and the fitted overlay calibrated.yaml (as plain data)."""

from __future__ import annotations

import numpy as np

from softnav.calibrate.fit import Calibration, ProbeSet
from softnav.calibrate.forward import predict_registered
from softnav.calibrate.params import DEG
from softnav.config import Config, config_overlay, overlay_config

__all__ = ["calibrated_overlay", "calibration_json"]


def _f(v):
    return None if v is None else float(v)


def calibration_json(res: Calibration, data: ProbeSet, probe_path: str = "") -> dict:
    """The calibration.json mapping (docs/calibration.md lists its keys)."""
    L = res.layout
    names, A = L.quantities()
    q0, q1 = A @ res.P_initial, A @ res.P_reported
    std = np.sqrt(np.clip(np.diag(res.cov_q), 0.0, None))
    truth = data.truth or {}
    params: dict[str, dict] = {}
    for k, name in enumerate(names):
        entry: dict = {"initial": float(q0[k]), "value": float(q1[k]), "std": float(std[k])}
        if name in truth:
            entry["truth"] = float(truth[name])
            entry["error"] = float(q1[k] - truth[name])
            if truth[name] != 0 and not name.startswith(("rotation", "translation", "coil", "offset_", "chamber_")):
                entry["relative_error"] = float((q1[k] - truth[name]) / truth[name])
        params[name] = entry
    for xname, other, r, _ in res.held:
        if xname in params:  # a reported parameter that is a free coordinate itself
            params[xname].update(std=None, identifiable=False, note=_held_note(other, r))
    hysteresis = None
    if res.band is not None:
        band, held = res.band
        entry = {"initial": 0.0, "value": band.band_kpa, "std": band.std_kpa}
        if truth.get("hysteresis_band_kpa") is not None:
            t = float(truth["hysteresis_band_kpa"])
            entry.update(truth=t, error=band.band_kpa - t)
            if t != 0:
                entry["relative_error"] = (band.band_kpa - t) / t
        params["hysteresis_band_kpa"] = entry
        hysteresis = {
            "model": "play operator on each chamber's pressure, full band (softnav.calibrate.hysteresis)",
            "band_kpa": band.band_kpa,
            "std_kpa": band.std_kpa,
            "weighted_residual_rms": {"before": band.cost_before, "after": band.cost_after},
            "gauss_newton_steps": band.steps,
            "method": "pairs" if held.get("pairs") else "sequence",
            "pairs": int(held.get("pairs") or 0),
            "held_out_rms_mm": {k: _f(held.get(k)) for k in ("without", "with_band")},
        }
    r = L.n_fem
    Preg = res.P_reported[r:]
    reg = {
        "frame": "x_tracker = R x_base + t (R = exp([w]), w the rotation vector)",
        "rotation_vector_deg": (Preg[0:3] / DEG).tolist(),
        "rotation_matrix": _rotation(Preg[0:3]).tolist(),
        "translation_mm": Preg[3:6].tolist(),
        "coil_offset_mm": float(Preg[6]),
    }
    if truth and all(f"rotation_{a}_deg" in truth for a in "xyz"):
        from softnav.calibrate import rigid

        wt = np.array([truth[f"rotation_{a}_deg"] for a in "xyz"]) * DEG
        tt = np.array([truth[f"translation_{a}_mm"] for a in "xyz"])
        dR = _rotation(Preg[0:3]) @ _rotation(wt).T
        reg["rotation_error_deg"] = float(np.linalg.norm(rigid.log_rotation(dR)) / DEG)
        reg["translation_error_mm"] = float(np.linalg.norm(Preg[3:6] - tt))
        if "coil_offset_mm" in truth:
            reg["coil_offset_error_mm"] = float(Preg[6] - truth["coil_offset_mm"])
        # what the calibration found: the identity, and the lab's measured registration
        reg["identity_rotation_error_deg"] = float(np.linalg.norm(wt) / DEG)
        reg["identity_translation_error_mm"] = float(np.linalg.norm(tt))
        rp = res.prior
        if rp is not None:
            dP = _rotation(np.asarray(rp.rotation_deg) * DEG) @ _rotation(wt).T
            reg["prior_rotation_error_deg"] = float(np.linalg.norm(rigid.log_rotation(dP)) / DEG)
            reg["prior_translation_error_mm"] = float(np.linalg.norm(np.asarray(rp.translation_mm) - tt))
    if res.prior is not None:
        reg["prior"] = res.prior.model_dump(mode="json")
    corr = res.corr()
    return {
        "probe": str(probe_path),
        "points": {"usable": len(data.pressure_kpa), "fit": len(res.fit_idx), "held_out": len(res.hold_idx)},
        "fit_rows": data.rows[res.fit_idx].tolist(),
        "held_out_rows": data.rows[res.hold_idx].tolist(),
        "free": L.x_names,
        "parameters": params,
        "registration": reg,
        "hysteresis": hysteresis,
        "prediction_rms_mm": {k: _f(v) for k, v in res.rms.items() if not k.endswith("_deg")},
        "prediction_rms_axis_deg": {k.removesuffix("_deg"): _f(v) for k, v in res.rms.items() if k.endswith("_deg")},
        "registration_only_rms_mm": {k: _f(v) for k, v in res.registered_only.items()},
        "correlation": {"names": names, "matrix": np.round(corr, 6).tolist()},
        "noise_model": _noise_json(res),
        "not_identifiable": [
            {"parameter": a, "correlated_with": b, "r": float(r), "held_at_x": float(x)} for a, b, r, x in res.held
        ],
        "optimizer": {"method": "trf", "evaluations": res.evaluations, "message": res.message},
        "seconds": float(res.seconds),
    }


def _held_note(other: str, r: float) -> str:
    return f"not identifiable: r = {r:.3f} with {other} (held, not fitted)"


def _noise_json(res: Calibration) -> dict:
    sp, sa, umax = res.units
    out: dict = {"birge_ratio": float(res.birge_ratio)}
    nm = res.noise
    if nm is None:
        out["model"] = "white, scaled by the stage-1 Birge ratio"
        return out
    out.update(
        model="white + model discrepancy (Gaussian process over pressure, REML; softnav.calibrate.noise)",
        position_white_mm=float(np.sqrt(nm.white[0]) * sp),
        position_model_mm=float(np.sqrt(nm.discrepancy[0]) * sp),
        axis_white_deg=float(np.sqrt(nm.white[1]) * sa),
        axis_model_deg=float(np.sqrt(nm.discrepancy[1]) * sa),
        length_kpa=float(nm.length * umax),
    )
    return out


def _rotation(w):
    from softnav.calibrate import rigid

    return rigid.rotation(w)


def calibrated_overlay(cfg: Config, res: Calibration) -> dict:
    """What the calibration fitted, as a config overlay (a nested mapping of only the values
    that differ from ``cfg``): robot.material, robot.wrapping.fibre_modulus_mpa,
    robot.chamber_gains (and sweep.symmetry_copies: false if they differ), the calibrate
    registration, the play band calibrate.hysteresis_kpa and the prediction RMS
    track.model_error_mm (held out, else over the fit: the host's tracker checks,
    softnav.control.monitor). Every other value is the
    config's: the stages after calibrate read the config overlaid with this, never a copy.
    A fitted value that gives no valid config raises ConfigError."""
    new = res.layout.apply(cfg, res.P_final)
    if res.band is not None:  # the fitted play band, for the open-loop feedforward
        new = new.model_copy(
            update={"calibrate": new.calibrate.model_copy(update={"hysteresis_kpa": float(res.band[0].band_kpa)})}
        )
    rms = res.rms.get("held_out_after") or res.rms.get("fit_after")
    if rms:  # the calibrated model's uncertainty, for the tracker's innovation test
        new = new.model_copy(update={"track": new.track.model_copy(update={"model_error_mm": float(rms)})})
    overlay = config_overlay(cfg, new)
    overlay_config(cfg, overlay, "the fitted parameters")  # what is written must load
    return overlay


def shapes_for_figure(res: Calibration, data: ProbeSet, count: int = 4) -> list:
    """(label, before (L, 3), after (L, 3), measured tip) in the tracker frame for up to
    ``count`` held-out points (fit points if none are held out), the most bent first."""
    idx = res.hold_idx if len(res.hold_idx) else res.fit_idx
    if res.before.backbone_mm is None or res.after.backbone_mm is None or not len(idx):
        return []
    bend = np.linalg.norm(res.after.axis_base[idx, :2], axis=1)
    pick = idx[np.argsort(-bend)[:count]]
    out = []
    nf = res.layout.n_fem
    for i in pick:
        b, a = res.before.backbone_mm[i], res.after.backbone_mm[i]
        zb, za = np.zeros_like(b), np.zeros_like(a)
        zb[:, 2], za[:, 2] = 1.0, 1.0  # axes unused for the centre lines (coil offset 0)
        Pb, Pa = res.P_initial[nf:].copy(), res.P_final[nf:].copy()
        Pb[6] = Pa[6] = 0.0
        bb, _ = predict_registered(b, zb, Pb)
        aa, _ = predict_registered(a, za, Pa)
        label = f"row {int(data.rows[i])}: {np.round(data.pressure_kpa[i], 1).tolist()} kPa"
        out.append((label, bb, aa, data.position_mm[i]))
    return out
