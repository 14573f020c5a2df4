"""Output paths: atomic writes of the small text outputs (JSON, Markdown), a temporary sibling
renamed into place and removed if the write fails, so a failed run never leaves half a file or
replaces a result; and the check that an output path does not collide with what exists."""

from __future__ import annotations

import os
from pathlib import Path

from softnav.errors import InputError

__all__ = ["check_output", "write_text"]


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def check_output(path: str | Path, folder: bool, option: str = "-o") -> Path:
    """``path`` as an output a command may create or replace, checked before any work starts.

    Refused with an :class:`~softnav.errors.InputError` of one line naming ``option`` and the
    path (nothing is removed or written): a folder output naming an existing file, a file
    output naming an existing folder, and a path below an existing file. An existing output
    of the right kind is accepted (a stage replaces it whole when it completes).
    """
    path = Path(path)
    if folder and path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: is an existing file; this output is a folder")
    if not folder and path.is_dir():
        raise InputError(f"{option} {path}: is an existing folder; this output is a file")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{option} {path}: {parent} is a file, not a folder")
            break
    return path
