"""Stage ``lookup``: sweep.h5 + cfg.cavity -> lookup.h5 (targeting points s_i, paper eq. 3).

Every sweep sample is carried over row for row.  Converged samples get the first
hit of their tip axis with the cavity surface S; the flags say why a sample has
no targeting point:

* ``converged = False`` -- the FEM case did not converge (never used, never dropped);
* ``inside = False`` (converged) -- the tip lies outside S;
* ``hit = False`` (converged, inside) -- the tip axis misses S.

:func:`load` is the reader for the tracking stage: it rebuilds the cavity from the
config, checks it is the one the targets were computed on, and returns the table.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from softnav.config import Config, section_hash
from softnav.errors import InputError
from softnav.geometry.cavity import Cavity, cavity_from_config
from softnav.io import schema
from softnav.lookup.table import SampleTable

logger = logging.getLogger(__name__)

#: Sweep datasets copied into lookup.h5 unchanged.
CARRIED = ("pressure_kpa", "tip_position_mm", "tip_axis", "dpos_du", "daxis_du", "converged", "derived")


def samples_sha256(samples: dict) -> str:
    """SHA-256 of the carried sweep datasets (names, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    for name in CARRIED:
        arr = np.ascontiguousarray(samples[name])
        h.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def compute_targets(samples: dict, cavity: Cavity) -> dict:
    """Targeting points and flags for every sample (only converged, finite rows are intersected).

    Parameters
    ----------
    samples : dict
        ``pressure_kpa`` (M, N), ``tip_position_mm`` (M, 3), ``tip_axis`` (M, 3), ``converged`` (M,).
    cavity : Cavity

    Returns
    -------
    dict
        ``target_point_mm`` (M, 3) NaN where not hit, ``target_distance_mm`` (M,),
        ``hit`` (M,) bool, ``inside`` (M,) bool.
    """
    pos = np.asarray(samples["tip_position_mm"], dtype=float)
    axis = np.asarray(samples["tip_axis"], dtype=float)
    m = pos.shape[0]
    norm = np.linalg.norm(axis, axis=1) if m else np.zeros(0)
    usable = np.asarray(samples["converged"], dtype=bool) & np.all(np.isfinite(pos), axis=1) & (norm > 1e-12)
    usable &= np.all(np.isfinite(axis), axis=1)
    out = {
        "target_point_mm": np.full((m, 3), np.nan),
        "target_distance_mm": np.full(m, np.nan),
        "hit": np.zeros(m, dtype=bool),
        "inside": np.zeros(m, dtype=bool),
    }
    rows = np.flatnonzero(usable)
    if rows.size:
        hits = cavity.intersect(pos[rows], axis[rows])
        inside = np.asarray(cavity.contains(pos[rows]), dtype=bool)
        hit = hits.hit & inside
        out["inside"][rows] = inside
        out["hit"][rows] = hit
        out["target_point_mm"][rows[hit]] = hits.points[hit]
        out["target_distance_mm"][rows[hit]] = hits.distance[hit]
    return out


def summarise(flags: dict, converged: np.ndarray) -> dict:
    """Counts of samples, hits, misses (tip inside, axis misses S), tips outside, not converged."""
    conv = np.asarray(converged, dtype=bool)
    return {
        "samples": int(conv.size),
        "hits": int(flags["hit"].sum()),
        "misses": int((flags["inside"] & ~flags["hit"]).sum()),
        "outside": int((conv & ~flags["inside"]).sum()),
        "not_converged": int((~conv).sum()),
    }


def run(cfg: Config, sweep_path: str | Path, output: str | Path, base_dir: str | Path | None = None) -> dict:
    """Compute the targeting points of a sweep and write lookup.h5 atomically.

    Parameters
    ----------
    cfg : Config
        Uses ``cfg.cavity`` only.
    sweep_path : path
        sweep.h5.
    output : path
        lookup.h5 to (re)write.
    base_dir : path, optional
        Folder of the config file, against which a relative ``cavity.mesh_file`` is resolved.

    Returns
    -------
    dict
        The counts of :func:`summarise` plus ``cavity_sha256`` and ``output``.

    Raises
    ------
    InputError
        Missing or malformed sweep file, unreadable cavity mesh.
    """
    sweep = schema.read_sweep(sweep_path)
    cavity = cavity_from_config(cfg.cavity, base_dir)
    for key in ("config_sha256", "mesh_sha256", "u_max_kpa", "n_chambers"):
        if key not in sweep.attrs:
            raise InputError(f"{sweep_path}: sweep file lacks attribute {key!r}")
    flags = compute_targets(sweep.samples, cavity)
    samples = {name: np.asarray(sweep.samples[name]) for name in CARRIED}
    samples.update(flags)
    attrs = {
        "config_sha256": section_hash(cfg.cavity),
        "cavity_json": json.dumps(cavity.describe(), sort_keys=True),
        "cavity_sha256": cavity.sha256(),
        "sweep_config_sha256": str(sweep.attrs["config_sha256"]),
        "sweep_mesh_sha256": str(sweep.attrs["mesh_sha256"]),
        "sweep_samples_sha256": samples_sha256(samples),
        "u_max_kpa": float(sweep.attrs["u_max_kpa"]),
        "n_chambers": int(sweep.attrs["n_chambers"]),
    }
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    schema.write_lookup(output, schema.LookupData(samples=samples, attrs=attrs))
    info = summarise(flags, samples["converged"])
    logger.info("lookup: %s -> %s", info, output)
    return {**info, "cavity_sha256": attrs["cavity_sha256"], "output": str(output)}


def load(cfg: Config, lookup_path: str | Path, base_dir: str | Path | None = None) -> tuple[SampleTable, Cavity]:
    """The sample table of lookup.h5 and the cavity of ``cfg.cavity``, checked to match.

    Raises
    ------
    InputError
        Unreadable file, or a cavity whose hash differs from the one the targets were
        computed on (re-run ``softnav lookup``).
    """
    data = schema.read_lookup(lookup_path)
    cavity = cavity_from_config(cfg.cavity, base_dir)
    if cavity.sha256() != data.attrs["cavity_sha256"]:
        raise InputError(
            f"{lookup_path}: targets were computed on a different cavity "
            f"({data.cavity.get('type')}, sha256 {str(data.attrs['cavity_sha256'])[:12]}...) than cfg.cavity; "
            "re-run `softnav lookup`"
        )
    try:
        return SampleTable.from_lookup(data), cavity
    except ValueError as exc:
        raise InputError(f"{lookup_path}: {exc}") from None
