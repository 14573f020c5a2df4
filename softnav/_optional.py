"""Optional dependencies: the extras of pyproject.toml, imported where they are used.

``softnav[cluster]`` (dask.distributed: ``--scheduler``), ``softnav[video]``
(imageio-ffmpeg: ``softnav view`` to MP4), ``softnav[verify]`` (felupe and tensortrax: the
reference model of the tests and benchmarks), ``softnav[teleop]`` (pygame: the gamepad and
the live window), ``softnav[lab]`` (pyigtl and scikit-surgerynditracker: the OpenIGTLink and
NDI tracker sources, the simulated PLUS server, the Slicer publisher). A missing one is an
:class:`~softnav.errors.InputError` (exit 2) whose one line names the extra to install.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from softnav.errors import InputError

__all__ = ["require"]


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import ``module`` (dotted name) for ``what``, or raise InputError naming ``extra``.

    Only the absence of ``module`` itself (or of a package it is part of) is translated; an
    ImportError raised inside an installed module propagates unchanged.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name is None or not (module == exc.name or module.startswith(exc.name + ".")):
            raise
        raise InputError(f"softnav: {what} needs the {extra} extra: pip install 'softnav[{extra}]'") from None
