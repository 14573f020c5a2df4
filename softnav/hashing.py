"""The one content hash of softnav: of a config section, a mapping, a file or a folder.

Every cache key, every ``*_sha256`` attribute of an HDF5 file and every pipeline stamp is
made here, so that "the same input" means the same thing everywhere:

* a pydantic model (a config section) or a plain mapping / list / number hashes as its
  normalised JSON (sorted keys, no whitespace);
* a path hashes as its bytes; a folder as the sorted list of (relative name, file hash)
  of its visible files (hidden temporaries and pipeline stamps left out).

:func:`sections_hash` is the ``config_sha256`` that each output file records: the hash
of exactly the config sections its stage declares (see docs/schema.md).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel

__all__ = ["STAMP_SUFFIX", "content_hash", "file_hash", "section_hashes", "sections_hash"]

#: pipeline stamps beside an output (left out of a folder's hash)
STAMP_SUFFIX = ".stamp.json"


def _normalise(obj: Any) -> Any:
    if isinstance(obj, BaseModel):
        return obj.model_dump(mode="json")
    if isinstance(obj, Mapping):
        return {str(k): _normalise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_normalise(v) for v in obj]
    return obj


def content_hash(obj: Any) -> str:
    """sha256 (hex) of a config model, a JSON-like value, or (for a ``Path``) a file or folder."""
    if isinstance(obj, Path):
        return file_hash(obj)
    blob = json.dumps(_normalise(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def file_hash(path: str | Path) -> str:
    """sha256 of a file's bytes, or of a folder's (relative name, file hash) list."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(path.rglob("*")):
            rel = p.relative_to(path)
            if (
                p.is_file()
                and not any(part.startswith(".") for part in rel.parts)
                and not p.name.endswith(STAMP_SUFFIX)
            ):
                h.update(rel.as_posix().encode() + b"\0" + file_hash(p).encode())
        return h.hexdigest()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def section_hashes(cfg: BaseModel, names: Iterable[str]) -> dict[str, str]:
    """``{section name: content_hash(section)}`` for the dotted ``names`` of ``cfg``
    (``"config"`` is the whole config)."""
    out = {}
    for name in names:
        obj: Any = cfg
        if name != "config":
            for part in name.split("."):
                obj = getattr(obj, part)
        out[name] = content_hash(obj)
    return out


def sections_hash(cfg: BaseModel, names: Iterable[str]) -> str:
    """One hash of the named sections of ``cfg`` (the ``config_sha256`` of an output file)."""
    return content_hash(section_hashes(cfg, names))
