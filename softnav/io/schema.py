"""THE HDF5 schema: every group, dataset and attribute name softnav writes lives here.

Files (all carry attributes ``schema_version``, ``softnav_version``, ``kind``,
``config_sha256`` of the normalised config section that made them, and input hashes):

mesh.h5   kind="mesh"
  /mesh/points (n,3) f8 mm, /mesh/hexes (h,8) i8 (VTK order), /mesh/hex_part, hex_sector,
  hex_layer (h,) i4, /mesh/trusses (t,2) i8, /mesh/truss_chamber (t,) i4,
  /mesh/truss_area_mm2 (t,) f8, /mesh/base_nodes, /mesh/tip_nodes (k,) i8,
  /mesh/pressure_faces/chamber_K (f,4) i8; attrs n_chambers, mesh_sha256.

sweep.h5  kind="sweep"   (see docs/schema.md)
  /samples/pressure_kpa (M,N) f8, tip_position_mm (M,3), tip_axis (M,3), tip_rotation (M,3,3),
  bending_deg, steering_deg (M,), converged (M,) bool, derived (M,) bool, source_index (M,) i8,
  newton_iterations (M,) i4, residual (M,) f8, solve_seconds (M,) f8,
  dpos_du (M,3,N) mm/kPa, daxis_du (M,3,N) 1/kPa, done (M,) bool,
  optional /samples/displacement_mm (M,n,3) f4 chunked+compressed;
  attrs mesh_sha256, u_max_kpa, n_solved, grid_levels_kpa.
  Every chunked dataset has fletcher32 checksums; reading a corrupted chunk raises.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from softnav import __version__
from softnav.errors import InputError
from softnav.mesh.build import Mesh

SCHEMA_VERSION = 1

MESH_FIELDS = (
    "points", "hexes", "hex_part", "hex_sector", "hex_layer", "trusses", "truss_chamber",
    "truss_area_mm2", "base_nodes", "tip_nodes",
)


def mesh_sha256(mesh: Mesh) -> str:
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


def open_checked(path: str | Path, kind: str, mode: str = "r"):
    """Open an HDF5 file and check it is a softnav file of ``kind``; errors name the file."""
    import h5py

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    try:
        f = h5py.File(path, mode)
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None
    got = f.attrs.get("kind")
    if got != kind or f.attrs.get("schema_version") != SCHEMA_VERSION:
        f.close()
        raise InputError(f"{path}: expected a softnav '{kind}' file (schema {SCHEMA_VERSION}), found kind={got!r}")
    return f


def atomic_path(path: str | Path) -> Path:
    """A temporary sibling path to write to before ``os.replace`` into ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_mesh(path: str | Path, mesh: Mesh, config_sha256: str) -> str:
    """Write mesh.h5 atomically; returns the mesh hash."""
    import h5py

    path = Path(path)
    tmp = atomic_path(path)
    digest = mesh_sha256(mesh)
    with h5py.File(tmp, "w") as f:
        _stamp(f, "mesh", config_sha256, mesh_sha256=digest, n_chambers=mesh.n_chambers)
        g = f.create_group("mesh")
        for name in MESH_FIELDS:
            g.create_dataset(name, data=getattr(mesh, name))
        pf = g.create_group("pressure_faces")
        for k, faces in enumerate(mesh.pressure_faces):
            pf.create_dataset(f"chamber_{k}", data=faces)
        for k, v in mesh.info.items():
            g.attrs[k] = v
    os.replace(tmp, path)
    return digest


def read_mesh(path: str | Path) -> Mesh:
    with open_checked(path, "mesh") as f:
        g = f["mesh"]
        data = {name: g[name][()] for name in MESH_FIELDS}
        n = int(f.attrs["n_chambers"])
        faces = [g["pressure_faces"][f"chamber_{k}"][()] for k in range(n)]
        info = dict(g.attrs)
    return Mesh(**data, pressure_faces=faces, n_chambers=n, info=info)


@dataclass(frozen=True)
class Stamp:
    config_sha256: str
    softnav_version: str
    schema_version: int


# ----------------------------------------------------------------------------- sweep.h5

#: Per-sample datasets of /samples, with dtype and trailing shape ("N" = chambers).
SWEEP_FIELDS = {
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
    "source_index": ("i8", ()),
    "rotation_steps": ("i4", ()),
    "newton_iterations": ("i4", ()),
    "residual": ("f8", ()),
    "solve_seconds": ("f8", ()),
}


@dataclass
class SweepData:
    """Everything in sweep.h5 (see the module docstring). ``samples`` maps each name of
    SWEEP_FIELDS to an (M, ...) array; ``displacement_mm`` (M_solved, n, 3) or None,
    rows aligned with the solved (non-derived) samples; ``attrs`` the file attributes."""

    samples: dict
    attrs: dict
    displacement_mm: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.samples["pressure_kpa"].shape[0])


def write_sweep(path: str | Path, data: SweepData) -> None:
    """Write sweep.h5 atomically (temporary sibling + rename). Chunked datasets carry
    fletcher32 checksums so that a damaged file is detected on read."""
    import h5py

    path = Path(path)
    tmp = atomic_path(path)
    attrs = dict(data.attrs)
    with h5py.File(tmp, "w") as f:
        _stamp(f, "sweep", attrs.pop("config_sha256"), **attrs)
        g = f.create_group("samples")
        for name, (dtype, _) in SWEEP_FIELDS.items():
            arr = np.asarray(data.samples[name], dtype=dtype)
            g.create_dataset(name, data=arr, chunks=True if arr.size else None,
                             fletcher32=bool(arr.size), shuffle=bool(arr.size))
        if data.displacement_mm is not None:
            d = np.asarray(data.displacement_mm, dtype="f4")
            g.create_dataset("displacement_mm", data=d, chunks=(1,) + d.shape[1:], compression="gzip",
                             compression_opts=4, shuffle=True, fletcher32=True)
    os.replace(tmp, path)


def read_sweep(path: str | Path, displacements: bool = False) -> SweepData:
    """Read sweep.h5; a checksum failure or truncation is an InputError naming the file."""
    path = Path(path)
    with open_checked(path, "sweep") as f:
        try:
            g = f["samples"]
            samples = {name: g[name][()] for name in SWEEP_FIELDS}
            disp = g["displacement_mm"][()] if displacements and "displacement_mm" in g else None
        except (OSError, KeyError) as exc:
            raise InputError(f"{path}: damaged or incomplete sweep file ({exc})") from None
        attrs = {k: (v.item() if hasattr(v, "item") and np.ndim(v) == 0 else v) for k, v in f.attrs.items()}
    return SweepData(samples=samples, attrs=attrs, displacement_mm=disp)
