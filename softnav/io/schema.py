"""THE HDF5 schema: every file, group, dataset and attribute name softnav writes lives here.

This module is the only reader and writer of softnav's HDF5 files; the layout of each
(groups, datasets with shape, dtype and unit, attributes and the hashes they record) is
written out in ``docs/schema.md``.

=============  ========  =====================================  ===========================
file           kind      writer                                 reader
=============  ========  =====================================  ===========================
mesh.h5        "mesh"    :func:`write_mesh`                     :func:`read_mesh`
sweep.h5       "sweep"   :func:`write_sweep`                    :func:`read_sweep`
(truth sweep)  "sweep"   :func:`write_sweep`                    :func:`read_sweep`
lookup.h5      "lookup"  :func:`write_lookup`                   :func:`read_lookup`
track.h5       "track"   :func:`write_track`                    :func:`read_track`
probe.h5       "probe"   :func:`write_probe`                    :func:`read_probe`
=============  ========  =====================================  ===========================

Every file carries the root attributes ``kind``, ``schema_version`` (:data:`SCHEMA_VERSION`),
``softnav_version`` and ``config_sha256``; :func:`read_stamp` returns them (and the other
root attributes) of any kind. Every reader checks kind and schema version first
(:func:`open_checked`): a wrong one is an :class:`~softnav.errors.InputError` naming the
file, what was expected and what was found. Every writer writes a temporary sibling and
renames it into place (:func:`atomic_h5`), and removes the temporary when it fails, so a
failed write never leaves a partial file nor changes the destination.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from softnav import __version__
from softnav.errors import InputError
from softnav.mesh.build import Mesh

#: Root attribute ``schema_version`` of every file; a reader refuses any other. Bumped with
#: every change to a file's layout or to the meaning of a stored value (CHANGELOG.md); part
#: of every pipeline stage's cache key (softnav.stages.cache).
SCHEMA_VERSION = 5

# ----------------------------------------------------------------------------- mesh.h5
# layout: docs/schema.md, "mesh.h5"

#: Datasets of /mesh besides /mesh/pressure_faces/chamber_K.
MESH_FIELDS = (
    "points",
    "hexes",
    "hex_part",
    "hex_sector",
    "hex_layer",
    "wrap_faces",
    "wrap_chamber",
    "wrap_density_mm",
    "base_nodes",
    "tip_nodes",
)


def mesh_sha256(mesh: Mesh) -> str:
    """SHA-256 of the bytes of every MESH_FIELDS array in order, then of each chamber's pressure faces."""
    h = hashlib.sha256()
    for name in MESH_FIELDS:
        h.update(np.ascontiguousarray(getattr(mesh, name)).tobytes())
    for f in mesh.pressure_faces:
        h.update(np.ascontiguousarray(f).tobytes())
    return h.hexdigest()


def _stamp(f, kind: str, config_sha256: str, **attrs) -> None:
    f.attrs["schema_version"] = SCHEMA_VERSION
    f.attrs["softnav_version"] = __version__
    f.attrs["kind"] = kind
    f.attrs["config_sha256"] = config_sha256
    for k, v in attrs.items():
        f.attrs[k] = v


#: The file kinds this schema knows.
KINDS = ("mesh", "sweep", "lookup", "track", "probe")


def _scalar(v: Any) -> Any:
    """An HDF5 attribute value as a Python scalar (bytes decoded) when it is one."""
    if isinstance(v, bytes):
        return v.decode()
    return v.item() if hasattr(v, "item") and np.ndim(v) == 0 else v


def open_checked(path: str | Path, kind: str, mode: str = "r"):
    """Open an HDF5 file and check it is a softnav file of ``kind`` at :data:`SCHEMA_VERSION`.

    Raises
    ------
    InputError
        No such file, not HDF5, or another kind or schema version; the message names
        the file, what was expected and what was found.
    """
    import h5py

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        f = h5py.File(path, mode)
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    got_kind, got_version = _scalar(f.attrs.get("kind")), _scalar(f.attrs.get("schema_version"))
    if got_kind != kind or got_version != SCHEMA_VERSION:
        f.close()
        raise InputError(
            f"{path}: expected a softnav {kind!r} file of schema version {SCHEMA_VERSION}, "
            f"found kind={got_kind!r}, schema_version={got_version!r}"
        )
    return f


def atomic_path(path: str | Path) -> Path:
    """A temporary sibling path to write to before ``os.replace`` into ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextmanager
def atomic_h5(path: str | Path) -> Iterator[Any]:
    """An ``h5py.File`` open for writing on a temporary sibling of ``path``, renamed into
    ``path`` when the block ends without an error.

    If the block (or the rename) raises, the temporary file is removed and ``path`` is
    left as it was; the exception propagates.
    """
    import h5py

    path = Path(path)
    tmp = atomic_path(path)
    try:
        with h5py.File(tmp, "w") as f:
            yield f
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@dataclass(frozen=True)
class Stamp:
    """The root attributes of a softnav HDF5 file.

    Attributes
    ----------
    kind : str
    schema_version : int
    softnav_version : str
        Version of softnav that wrote the file.
    config_sha256 : str
        Hash of the config the file was made from (which sections: docs/schema.md).
    attrs : dict
        Every root attribute (the four above included), as Python scalars or arrays.
    """

    kind: str
    schema_version: int
    softnav_version: str
    config_sha256: str
    attrs: dict = field(default_factory=dict)


def read_stamp(path: str | Path, kind: str) -> Stamp:
    """The root attributes of a file of ``kind`` (checked as every reader checks it)."""
    with open_checked(path, kind) as f:
        attrs = _root_attrs(f)
    return Stamp(
        kind=attrs["kind"],
        schema_version=int(attrs["schema_version"]),
        softnav_version=str(attrs.get("softnav_version", "")),
        config_sha256=str(attrs.get("config_sha256", "")),
        attrs=attrs,
    )


def _root_attrs(f) -> dict:
    return {k: _scalar(v) for k, v in f.attrs.items()}


def write_mesh(path: str | Path, mesh: Mesh, config_sha256: str) -> str:
    """Write mesh.h5 atomically; returns the mesh hash."""
    digest = mesh_sha256(mesh)
    with atomic_h5(path) as f:
        _stamp(f, "mesh", config_sha256, mesh_sha256=digest, n_chambers=mesh.n_chambers)
        g = f.create_group("mesh")
        for name in MESH_FIELDS:
            g.create_dataset(name, data=getattr(mesh, name))
        pf = g.create_group("pressure_faces")
        for k, faces in enumerate(mesh.pressure_faces):
            pf.create_dataset(f"chamber_{k}", data=faces)
        for k, v in mesh.info.items():
            g.attrs[k] = v
    return digest


def read_mesh(path: str | Path) -> Mesh:
    """Read mesh.h5; a missing dataset or attribute is an InputError naming the file."""
    with open_checked(path, "mesh") as f:
        try:
            g = f["mesh"]
            data = {name: g[name][()] for name in MESH_FIELDS}
            n = int(f.attrs["n_chambers"])
            faces = [g["pressure_faces"][f"chamber_{k}"][()] for k in range(n)]
            info = {k: _scalar(v) for k, v in g.attrs.items()}
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete mesh file ({exc})") from None
    return Mesh(**data, pressure_faces=faces, n_chambers=n, info=info)


# ----------------------------------------------------------------------------- sweep.h5
# layout: docs/schema.md, "sweep.h5"

#: Per-sample datasets of /samples, with dtype and trailing shape ("N" = chambers).
SWEEP_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "pressure_kpa": ("f8", ("N",)),
    "tip_position_mm": ("f8", (3,)),
    "tip_axis": ("f8", (3,)),
    "tip_rotation": ("f8", (3, 3)),
    "bending_deg": ("f8", ()),
    "steering_deg": ("f8", ()),
    "chamber_volume_mm3": ("f8", ("N",)),
    "dpos_du": ("f8", (3, "N")),
    "daxis_du": ("f8", (3, "N")),
    "converged": ("bool", ()),
    "derived": ("bool", ()),
    "mirrored": ("bool", ()),
    "source_index": ("i8", ()),
    "rotation_steps": ("i4", ()),
    "newton_iterations": ("i4", ()),
    "residual": ("f8", ()),
    "solve_seconds": ("f8", ()),
}


#: Optional per-sample datasets of /samples and /lookup (absent from files written before
#: them, and from sweeps of other sources): the exact tip compliance, d(tip position)/d(tip
#: force) (mm/N) and d(tip axis)/d(tip force) (1/N), both (3, 3) in the frame of the tip pose
COMPLIANCE_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "dpos_df": ("f8", (3, 3)),
    "daxis_df": ("f8", (3, 3)),
}


def _write_optional(group, samples: dict) -> None:
    """The COMPLIANCE_FIELDS present in ``samples``."""
    _write_fields(group, {k: v for k, v in COMPLIANCE_FIELDS.items() if samples.get(k) is not None}, samples)


def _read_optional(group) -> dict:
    """The COMPLIANCE_FIELDS present in ``group``."""
    return {name: group[name][()] for name in COMPLIANCE_FIELDS if name in group}


#: The per-solve datasets /holdout and /lookup share: the pressure, the tip pose and its
#: sensitivities, and whether the solve converged, with dtype and trailing shape ("N" = chambers).
TIP_SOLVE_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "pressure_kpa": ("f8", ("N",)),
    "tip_position_mm": ("f8", (3,)),
    "tip_axis": ("f8", (3,)),
    "dpos_du": ("f8", (3, "N")),
    "daxis_du": ("f8", (3, "N")),
    "converged": ("bool", ()),
}

#: Per-point datasets of /holdout: the sweep's held-out FEM solves (softnav.sweep.holdout)
#: and the table's error there, with dtype and trailing shape ("N" = chambers).
HOLDOUT_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    **TIP_SOLVE_FIELDS,
    "newton_iterations": ("i4", ()),
    "table_position_error_mm": ("f8", ()),
    "table_axis_error_deg": ("f8", ()),
}

#: Root attributes of sweep.h5 summarising /holdout (softnav.sweep.holdout.summary): the
#: table's held-out error, max and RMS over the converged points (NaN without any).
HOLDOUT_ATTRS = (
    "holdout_points",
    "holdout_converged",
    "holdout_position_max_mm",
    "holdout_position_rms_mm",
    "holdout_axis_max_deg",
    "holdout_axis_rms_deg",
)


def empty_holdout(n_chambers: int) -> dict:
    """A /holdout of no points (a sweep with ``sweep.holdout_points: 0``)."""
    return {
        name: np.zeros(_expected_shape(trailing, 0, n_chambers), dtype=dtype)
        for name, (dtype, trailing) in HOLDOUT_FIELDS.items()
    }


@dataclass
class SweepData:
    """Everything in sweep.h5 (docs/schema.md). ``samples`` maps each name of
    SWEEP_FIELDS to an (M, ...) array; ``displacement_mm`` (M_grid, n, 3) or None, rows
    aligned with the grid rows (:func:`grid_rows`: solved, or mirror images of solved rows);
    ``holdout`` each name of HOLDOUT_FIELDS to an (H, ...) array (None: written empty);
    ``attrs`` the file attributes (with HOLDOUT_ATTRS where the table's error is known)."""

    samples: dict
    attrs: dict
    displacement_mm: Any = None  # (M_grid, n, 3) array, or a row stream (.shape, .rows())
    holdout: dict | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples (rows)."""
        return int(self.samples["pressure_kpa"].shape[0])


def grid_rows(samples: dict) -> np.ndarray:
    """Mask of the grid rows of a sweep (the first rows: every swept grid point, solved or
    the mirror image of a solved one; these carry displacements), as opposed to the
    rotational symmetry copies that follow them."""
    return np.asarray(samples["rotation_steps"]) == 0


def _write_fields(group, fields: dict, samples: dict) -> None:
    """One dataset per field, chunked with fletcher32 checksums (non-empty ones)."""
    for name, (dtype, _) in fields.items():
        arr = np.asarray(samples[name], dtype=dtype)
        group.create_dataset(
            name, data=arr, chunks=True if arr.size else None, fletcher32=bool(arr.size), shuffle=bool(arr.size)
        )


def write_sweep(path: str | Path, data: SweepData) -> None:
    """Write sweep.h5 atomically (temporary sibling + rename). Chunked datasets carry
    fletcher32 checksums so that a damaged file is detected on read."""
    attrs = dict(data.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "sweep", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("samples")
        _write_fields(g, SWEEP_FIELDS, data.samples)
        _write_optional(g, data.samples)
        holdout = data.holdout
        if holdout is None:
            holdout = empty_holdout(int(np.shape(data.samples["pressure_kpa"])[1]))
        _write_fields(f.create_group("holdout"), HOLDOUT_FIELDS, holdout)
        disp = data.displacement_mm
        if disp is not None:
            # an array, or a stream with .shape and .rows() -> (row, (n, 3)) written one by one
            shape = tuple(disp.shape)
            ds = g.create_dataset(
                "displacement_mm",
                shape=shape,
                dtype="f4",
                chunks=(1, *shape[1:]),
                compression="gzip",
                compression_opts=4,
                shuffle=True,
                fletcher32=True,
            )
            if hasattr(disp, "rows"):
                for row, values in disp.rows():
                    ds[row] = values
            else:
                ds[...] = np.asarray(disp, dtype="f4")


def read_sweep(path: str | Path, displacements: bool = False) -> SweepData:
    """Read sweep.h5; a checksum failure or truncation is an InputError naming the file."""
    path = Path(path)
    with open_checked(path, "sweep") as f:
        try:
            g = f["samples"]
            # files written before mirror copies existed have no /samples/mirrored: none are
            samples = {name: g[name][()] for name in SWEEP_FIELDS if name != "mirrored" or name in g}
            samples.setdefault("mirrored", np.zeros(len(samples["derived"]), bool))
            samples.update(_read_optional(g))
            disp = g["displacement_mm"][()] if displacements and "displacement_mm" in g else None
            holdout = {name: f["holdout"][name][()] for name in HOLDOUT_FIELDS}
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete sweep file ({exc})") from None
        attrs = _root_attrs(f)
    return SweepData(samples=samples, attrs=attrs, displacement_mm=disp, holdout=holdout)


# ----------------------------------------------------------------------------- lookup.h5
# layout: docs/schema.md, "lookup.h5"

#: Per-sample datasets of /lookup, with dtype and trailing shape ("N" = chambers).
LOOKUP_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    **TIP_SOLVE_FIELDS,
    "derived": ("bool", ()),
    "target_point_mm": ("f8", (3,)),
    "target_distance_mm": ("f8", ()),
    "hit": ("bool", ()),
    "inside": ("bool", ()),
}

#: Datasets of /nodes: the sweep's samples (in the frame of /lookup) the table's interpolant
#: is built from (softnav.lookup.interp); /lookup holds its targets, resampled at
#: ``lookup.points_per_axis`` or the nodes themselves. Absent: /lookup is its own nodes.
LOOKUP_NODE_FIELDS = ("pressure_kpa", "tip_position_mm", "tip_axis", "dpos_du", "daxis_du", "converged")

#: File attributes of lookup.h5 besides the common stamp.
LOOKUP_ATTRS = (
    "cavity_json",
    "cavity_sha256",
    "sweep_config_sha256",
    "sweep_mesh_sha256",
    "sweep_samples_sha256",
    "u_max_kpa",
    "n_chambers",
)


@dataclass
class LookupData:
    """Everything in lookup.h5. ``samples`` maps each name of LOOKUP_FIELDS to an (M, ...)
    array; ``attrs`` holds the file attributes (``config_sha256`` and LOOKUP_ATTRS);
    ``nodes`` each name of LOOKUP_NODE_FIELDS to an (K, ...) array, or None (the samples
    are their own nodes)."""

    samples: dict
    attrs: dict
    nodes: dict | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples (rows)."""
        return int(self.samples["pressure_kpa"].shape[0])

    @property
    def cavity(self) -> dict:
        """The cavity description (``Cavity.describe()``) the targets were computed on."""
        import json

        return json.loads(self.attrs["cavity_json"])


def _expected_shape(trailing: tuple, m: int, n: int) -> tuple:
    return (m, *(n if d == "N" else d for d in trailing))


def _check_lookup_shapes(samples: dict, where: str) -> None:
    m, n = np.shape(samples["pressure_kpa"])
    for name, (_, trailing) in LOOKUP_FIELDS.items():
        want = _expected_shape(trailing, m, n)
        if np.shape(samples[name]) != want:
            raise InputError(f"{where}: /lookup/{name} has shape {np.shape(samples[name])}, expected {want}")


def write_lookup(path: str | Path, data: LookupData) -> None:
    """Write lookup.h5 atomically (temporary sibling + rename); ``data.attrs`` must hold
    ``config_sha256`` and every name of LOOKUP_ATTRS."""
    path = Path(path)
    missing = [k for k in ("config_sha256", *LOOKUP_ATTRS) if k not in data.attrs]
    if missing:
        raise ValueError(f"write_lookup: missing attributes {missing}")
    _check_lookup_shapes(data.samples, str(path))
    attrs = dict(data.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "lookup", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("lookup")
        _write_fields(g, LOOKUP_FIELDS, data.samples)
        _write_optional(g, data.samples)
        if data.nodes is not None:
            _write_fields(f.create_group("nodes"), {k: LOOKUP_FIELDS[k] for k in LOOKUP_NODE_FIELDS}, data.nodes)


def read_lookup(path: str | Path) -> LookupData:
    """Read lookup.h5; a missing dataset/attribute, a shape mismatch or a checksum failure is
    an InputError naming the file and the key."""
    path = Path(path)
    with open_checked(path, "lookup") as f:
        try:
            g = f["lookup"]
            samples = {name: g[name][()] for name in LOOKUP_FIELDS}
            samples.update(_read_optional(g))
            nodes = {name: f["nodes"][name][()] for name in LOOKUP_NODE_FIELDS} if "nodes" in f else None
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete lookup file ({exc})") from None
        attrs = _root_attrs(f)
    missing = [k for k in LOOKUP_ATTRS if k not in attrs]
    if missing:
        raise InputError(f"{path}: lookup file lacks attribute {missing[0]!r}")
    if np.ndim(samples["pressure_kpa"]) != 2:
        raise InputError(f"{path}: /lookup/pressure_kpa must be (M, N), got shape {np.shape(samples['pressure_kpa'])}")
    _check_lookup_shapes(samples, str(path))
    return LookupData(samples=samples, attrs=attrs, nodes=nodes)


# ----------------------------------------------------------------------------- track.h5
# layout: docs/schema.md, "track.h5"

#: Per-step datasets of /track: dtype ("str" = variable-length UTF-8) and trailing shape.
TRACK_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "time_s": ("f8", ()),
    "target_mm": ("f8", (3,)),
    "pointing_mm": ("f8", (3,)),
    "error_mm": ("f8", ()),
    "true_pointing_mm": ("f8", (3,)),
    "true_error_mm": ("f8", ()),
    "tip_position_mm": ("f8", (3,)),
    "tip_axis": ("f8", (3,)),
    "pressure_kpa": ("f8", ("N",)),
    "command_kpa": ("f8", ("N",)),
    "status": ("str", ()),
    "qp_status": ("str", ()),
    "n_neighbours": ("i4", ()),
    "fov_deg": ("f8", ()),
    "jacobian_cond": ("f8", ()),
    "step_seconds": ("f8", ()),
}

#: Optional per-step datasets of /track (a run with loads: written when logged, absent
#: from other runs): the controller's tip force estimate and its covariance
#: (controller.load_estimation), the contact it detected, and the simulated robot's true
#: tip and wall forces (plant.tip_load), all N in the robot base frame.
TRACK_LOAD_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "force_estimate_n": ("f8", (3,)),
    "force_covariance_n2": ("f8", (3, 3)),
    "contact_detected": ("bool", ()),
    "true_tip_force_n": ("f8", (3,)),
    "true_contact_force_n": ("f8", (3,)),
}

#: Datasets of /events (one row per device or host event).
TRACK_EVENT_FIELDS = {"time_s": "f8", "device": "str", "kind": "str", "detail": "str"}

#: File attributes of track.h5 besides the common stamp.
TRACK_ATTRS = (
    "lookup_sha256",
    "truth_sha256",
    "link",
    "status",
    "message",
    "rate_hz",
    "u_max_kpa",
    "n_chambers",
    "trajectory_points",
)


@dataclass
class TrackData:
    """Everything in track.h5: ``steps`` maps each name of TRACK_FIELDS to a (T, ...) array,
    ``events`` each name of TRACK_EVENT_FIELDS to an (E,) array, ``attrs`` the file attributes
    (``config_sha256`` and TRACK_ATTRS)."""

    steps: dict
    events: dict
    attrs: dict

    @property
    def n_steps(self) -> int:
        """Number of logged steps."""
        return int(np.shape(self.steps["time_s"])[0])

    @classmethod
    def blank(cls, n_steps: int, n_chambers: int, steps: dict | None = None, **attrs) -> "TrackData":
        """A complete log of ``n_steps`` rows: the given ``steps`` columns, every other
        TRACK_FIELDS column zero (status "ok"), no events, placeholder attributes overridden
        by ``attrs`` (for synthetic logs: tests, examples)."""
        cols = dict(steps or {})
        for name, (dtype, trailing) in TRACK_FIELDS.items():
            if name not in cols:
                shape = (n_steps, *(n_chambers if d == "N" else int(d) for d in trailing))
                cols[name] = np.array(["ok"] * n_steps, dtype=object) if dtype == "str" else np.zeros(shape, dtype)
        events = {k: np.zeros(0) if dt == "f8" else np.array([], dtype=object) for k, dt in TRACK_EVENT_FIELDS.items()}
        base = {"config_sha256": "0" * 64, "lookup_sha256": "", "truth_sha256": "", "link": "synthetic",
                "status": "completed", "message": "", "rate_hz": 20.0, "u_max_kpa": 55.0,
                "n_chambers": n_chambers, "trajectory_points": n_steps + 1}  # fmt: skip
        return cls(steps=cols, events=events, attrs={**base, **attrs})


def _h5_column(g, name: str, dtype: str, values) -> None:
    import h5py

    if dtype == "str":
        g.create_dataset(name, data=np.array([str(v) for v in values], dtype=object), dtype=h5py.string_dtype())
    else:
        g.create_dataset(name, data=np.asarray(values, dtype=dtype))


#: Optional root attributes of track.h5 measured over a run (docs/schema.md): the live
#: Jacobians' (``fem_async_*``, ``online_*``), the rom plant's (``plant_rom_*``) and the
#: real-time simulated robot's ticks (``device_*``); written by softnav.stages.track.
TRACK_RUN_ATTR_PREFIXES = ("fem_async_", "online_", "plant_rom_", "device_")


def write_track(path: str | Path, data: TrackData) -> None:
    """Write track.h5 atomically (temporary sibling + rename)."""
    path = Path(path)
    missing = [k for k in ("config_sha256", *TRACK_ATTRS) if k not in data.attrs]
    if missing:
        raise ValueError(f"write_track: missing attributes {missing}")
    attrs = dict(data.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "track", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("track")
        for name, (dtype, _) in TRACK_FIELDS.items():
            _h5_column(g, name, dtype, data.steps[name])
        for name, (dtype, _) in TRACK_LOAD_FIELDS.items():
            if name in data.steps:
                _h5_column(g, name, dtype, data.steps[name])
        e = f.create_group("events")
        for name, dtype in TRACK_EVENT_FIELDS.items():
            _h5_column(e, name, dtype, data.events[name])


def _h5_read_column(d):
    return d.asstr()[()] if d.dtype.kind == "O" else d[()]


def read_track(path: str | Path) -> TrackData:
    """Read track.h5; a missing dataset is an InputError naming the file and the key."""
    path = Path(path)
    with open_checked(path, "track") as f:
        try:
            steps = {name: _h5_read_column(f["track"][name]) for name in TRACK_FIELDS}
            steps.update({name: f["track"][name][()] for name in TRACK_LOAD_FIELDS if name in f["track"]})
            events = {name: _h5_read_column(f["events"][name]) for name in TRACK_EVENT_FIELDS}
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete track file ({exc})") from None
        attrs = _root_attrs(f)
    return TrackData(steps=steps, events=events, attrs=attrs)


# ----------------------------------------------------------------------------- teleop.h5
# layout: docs/schema.md, "teleop.h5": the track layout (/track, /events, TRACK_ATTRS) plus /teleop

#: Per-step datasets of /teleop: dtype and trailing shape.
TELEOP_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "input": ("f8", (2,)),
    "camera_x": ("f8", (3,)),
    "camera_y": ("f8", (3,)),
}


@dataclass
class TeleopData:
    """Everything in teleop.h5: ``track`` (a :class:`TrackData`: /track, /events and the
    attributes) and ``teleop``, each name of TELEOP_FIELDS to a (T, ...) array."""

    track: TrackData
    teleop: dict

    @property
    def n_steps(self) -> int:
        """Number of logged steps."""
        return self.track.n_steps


def write_teleop(path: str | Path, data: TeleopData) -> None:
    """Write teleop.h5 atomically: the track layout of ``data.track`` plus /teleop."""
    path = Path(path)
    tr = data.track
    missing = [k for k in ("config_sha256", *TRACK_ATTRS) if k not in tr.attrs]
    if missing:
        raise ValueError(f"write_teleop: missing attributes {missing}")
    for name, (_, trailing) in TELEOP_FIELDS.items():
        if np.shape(data.teleop[name]) != (tr.n_steps, *trailing):
            raise ValueError(f"write_teleop: /teleop/{name} has shape {np.shape(data.teleop[name])}")
    attrs = dict(tr.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "teleop", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("track")
        for name, (dtype, _) in TRACK_FIELDS.items():
            _h5_column(g, name, dtype, tr.steps[name])
        e = f.create_group("events")
        for name, dtype in TRACK_EVENT_FIELDS.items():
            _h5_column(e, name, dtype, tr.events[name])
        t = f.create_group("teleop")
        for name, (dtype, _) in TELEOP_FIELDS.items():
            _h5_column(t, name, dtype, data.teleop[name])


def read_teleop(path: str | Path) -> TeleopData:
    """Read teleop.h5; a missing dataset is an InputError naming the file and the key."""
    path = Path(path)
    with open_checked(path, "teleop") as f:
        try:
            steps = {name: _h5_read_column(f["track"][name]) for name in TRACK_FIELDS}
            events = {name: _h5_read_column(f["events"][name]) for name in TRACK_EVENT_FIELDS}
            teleop = {name: f["teleop"][name][()] for name in TELEOP_FIELDS}
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete teleop file ({exc})") from None
        attrs = _root_attrs(f)
    return TeleopData(track=TrackData(steps=steps, events=events, attrs=attrs), teleop=teleop)


def read_run(path: str | Path) -> TrackData:
    """The track part of a track.h5 or a teleop.h5 (what ``softnav view`` shows)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            kind = _scalar(f.attrs.get("kind"))
    except OSError:
        kind = None
    return read_teleop(path).track if kind == "teleop" else read_track(path)


# ----------------------------------------------------------------------------- probe.h5
# layout: docs/schema.md, "probe.h5"

#: Per-point datasets of /probe (one row per held calibration point, M rows): dtype and
#: trailing shape. Measured values are the means over the point's settled window; the
#: ``true_*`` columns are NaN for a real robot (only a simulated device knows them).
PROBE_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "index": ("i4", ()),  # position in the design sequence
    "phase": ("str", ()),  # "design" (a space-filling point) or "return" (towards zero)
    "time_s": ("f8", ()),  # host time at the end of the settled window
    "settle_s": ("f8", ()),  # how long the point was held before it counted as settled
    "settled": ("i1", ()),  # 1: the pose settled within the hold limit, 0: timed out
    "command_kpa": ("f8", ("N",)),
    "pressure_kpa": ("f8", ("N",)),  # the device's measured chamber pressures
    "tip_position_mm": ("f8", (3,)),  # tracker frame
    "tip_axis": ("f8", (3,)),  # tracker frame, unit
    "position_std_mm": ("f8", ()),  # scatter of the readings inside the settled window
    "true_pressure_kpa": ("f8", ("N",)),
    "true_tip_position_mm": ("f8", (3,)),  # robot base frame of the simulated robot
    "true_tip_axis": ("f8", (3,)),
}

#: Datasets of /stream: every tracker reading of the run (S rows), for plots and audits.
PROBE_STREAM_FIELDS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "time_s": ("f8", ()),
    "point": ("i4", ()),  # row of /probe being held (-1: moving between points)
    "command_kpa": ("f8", ("N",)),
    "pressure_kpa": ("f8", ("N",)),
    "tip_position_mm": ("f8", (3,)),
    "tip_axis": ("f8", (3,)),
}

#: File attributes of probe.h5 besides the common stamp.
PROBE_ATTRS = ("link", "status", "message", "design", "seed", "simulated", "u_max_kpa", "n_chambers")


@dataclass
class ProbeData:
    """Everything in probe.h5: ``points`` maps each name of PROBE_FIELDS to an (M, ...)
    array, ``stream`` each name of PROBE_STREAM_FIELDS to an (S, ...) array, ``attrs`` the
    file attributes (``config_sha256`` and PROBE_ATTRS)."""

    points: dict
    stream: dict
    attrs: dict

    @property
    def n_points(self) -> int:
        """Number of held probe points."""
        return int(np.shape(self.points["time_s"])[0])


def _check_columns(cols: dict, spec: dict, n_chambers: int, where: str) -> None:
    lengths = set()
    for name, (_, trailing) in spec.items():
        if name not in cols:
            raise ValueError(f"{where}: missing column {name!r}")
        shape = np.shape(cols[name])
        want = tuple(n_chambers if d == "N" else int(d) for d in trailing)
        if shape[1:] != want:
            raise ValueError(f"{where}: column {name!r} has shape {shape}, expected (rows, *{want})")
        lengths.add(shape[0])
    if len(lengths) > 1:
        raise ValueError(f"{where}: columns of different lengths {sorted(lengths)}")


def write_probe(path: str | Path, data: ProbeData) -> None:
    """Write probe.h5 atomically (temporary sibling + rename)."""
    path = Path(path)
    missing = [k for k in ("config_sha256", *PROBE_ATTRS) if k not in data.attrs]
    if missing:
        raise ValueError(f"write_probe: missing attributes {missing}")
    n = int(data.attrs["n_chambers"])
    _check_columns(data.points, PROBE_FIELDS, n, "write_probe /probe")
    _check_columns(data.stream, PROBE_STREAM_FIELDS, n, "write_probe /stream")
    attrs = dict(data.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "probe", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("probe")
        for name, (dtype, _) in PROBE_FIELDS.items():
            _h5_column(g, name, dtype, data.points[name])
        s = f.create_group("stream")
        for name, (dtype, _) in PROBE_STREAM_FIELDS.items():
            _h5_column(s, name, dtype, data.stream[name])


def read_probe(path: str | Path) -> ProbeData:
    """Read probe.h5; a missing dataset is an InputError naming the file and the key."""
    path = Path(path)
    with open_checked(path, "probe") as f:
        try:
            points = {name: _h5_read_column(f["probe"][name]) for name in PROBE_FIELDS}
            stream = {name: _h5_read_column(f["stream"][name]) for name in PROBE_STREAM_FIELDS}
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete probe file ({exc})") from None
        attrs = _root_attrs(f)
    return ProbeData(points=points, stream=stream, attrs=attrs)


# ----------------------------------------------------------------------------- rom.h5
# layout: docs/schema.md, "rom.h5" (kind "rom"; to join KINDS at the merge)

#: Datasets of /rom (the reduced model: softnav.rom); /rom/faces/chamber_K and
#: /rom/face_weights/chamber_K hold each chamber's sampled faces and their weights.
ROM_FIELDS: dict[str, str] = {
    "basis": "f8",  # (ndof, n) orthonormal POD modes, zero on the clamp
    "offset_mm": "f8",  # (ndof,) the affine offset u0 (u = u0 + basis q)
    "singular_values": "f8",  # (r,) of the rotated snapshot set
    "hexes": "i8",  # (E_h,) sampled solid cells
    "hex_weights": "f8",  # (E_h,) their ECSW weights
    "fibre_points": "i8",  # (E_f,) sampled fibre points of the wrap (rows of the model's fibre_conn)
    "fibre_point_weights": "f8",
    "validation_pressure_kpa": "f8",  # (V, N) held-out random pressures
    "validation_tip_error_mm": "f8",  # (V,) reduced vs full FEM tip position
    "validation_axis_error_deg": "f8",  # (V,) reduced vs full FEM tip axis
    "interior_pressure_kpa": "f8",  # (I, N) the extra interior training solves
}

#: Datasets of a local reduced model's rom.h5 (attribute ``model_kind`` "local", softnav.rom.local),
#: besides ROM_FIELDS: the lattice of full FEM states its cells' bases are made from.
LOCAL_ROM_FIELDS: dict[str, str] = {
    "lattice_levels_kpa": "f8",  # (L,) levels per chamber
    "lattice_index": "i8",  # (m, N) the solved nodes (one per rotation orbit with rotation_copies)
    "lattice_u_mm": "f8",  # (m, ndof) their full FEM displacement
    "lattice_du_mm_per_kpa": "f8",  # (m, ndof, N) their displacement sensitivities dU/dp
    "box_index": "i8",  # (b, N) lower corners of the boxes with an ECSW cell sample (b = 0: none)
    "box_offsets": "i8",  # (b + 1,) box i's cells are box_cells[box_offsets[i]:box_offsets[i + 1]]
    "box_cells": "i8",  # sampled solid cells of every box, concatenated
    "box_weights": "f8",  # their ECSW weights
}

#: File attributes of rom.h5 besides the common stamp (``errors_json``: the training errors).
ROM_ATTRS = (
    "sweep_sha256",
    "mesh_sha256",
    "element",
    "law",
    "n_chambers",
    "basis_size",
    "ecsw_tolerance",
    "errors_json",
)


@dataclass
class RomData:
    """Everything in rom.h5: ``arrays`` maps each name of ROM_FIELDS to its array,
    ``faces`` / ``face_weights`` the per-chamber face samples, ``attrs`` the file
    attributes (``config_sha256`` and ROM_ATTRS)."""

    arrays: dict
    faces: list
    face_weights: list
    attrs: dict


def write_rom(path: str | Path, data: RomData) -> None:
    """Write rom.h5 atomically (temporary sibling + rename)."""
    missing = [k for k in ("config_sha256", *ROM_ATTRS) if k not in data.attrs]
    missing += [k for k in ROM_FIELDS if k not in data.arrays]
    if missing:
        raise ValueError(f"write_rom: missing {missing}")
    attrs = dict(data.attrs)
    with atomic_h5(path) as f:
        _stamp(f, "rom", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("rom")
        for name, dtype in ROM_FIELDS.items():
            g.create_dataset(name, data=np.asarray(data.arrays[name], dtype=dtype))
        if attrs.get("model_kind") == "local":
            for name, dtype in LOCAL_ROM_FIELDS.items():
                g.create_dataset(name, data=np.asarray(data.arrays[name], dtype=dtype))
        fg, wg = g.create_group("faces"), g.create_group("face_weights")
        for k, (ids, w) in enumerate(zip(data.faces, data.face_weights)):
            fg.create_dataset(f"chamber_{k}", data=np.asarray(ids, "i8"))
            wg.create_dataset(f"chamber_{k}", data=np.asarray(w, "f8"))


def read_rom(path: str | Path) -> RomData:
    """Read rom.h5; a missing dataset or attribute is an InputError naming the file."""
    path = Path(path)
    with open_checked(path, "rom") as f:
        try:
            g = f["rom"]
            arrays = {name: g[name][()] for name in ROM_FIELDS}
            if _scalar(f.attrs.get("model_kind", "global")) == "local":
                arrays.update({name: g[name][()] for name in LOCAL_ROM_FIELDS})
            n = int(f.attrs["n_chambers"])
            faces = [g["faces"][f"chamber_{k}"][()] for k in range(n)]
            weights = [g["face_weights"][f"chamber_{k}"][()] for k in range(n)]
            attrs = _root_attrs(f)
            for k in ROM_ATTRS:
                attrs[k]
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete rom file ({exc})") from None
    return RomData(arrays=arrays, faces=faces, face_weights=weights, attrs=attrs)
