"""The stage contract: what every stage of softnav declares and returns.

A stage is one object (a :class:`Stage` subclass, one per module of this package) that
declares

* ``sections``: the config sections it depends on (dotted names, see
  :func:`softnav.hashing.section_hashes`); their hash is the ``config_sha256`` its output
  records and part of its cache key;
* ``inputs``: the upstream stages whose outputs it reads (by stage name);
  :meth:`Stage.inputs_for` gives them for one config (default ``inputs``): a stage that reads
  an input only in some modes (``track`` reads the controller's reduced model only with
  ``controller.jacobian: online``) adds it there;
* ``optional_inputs``: the upstream stages it reads only when the same pipeline runs them;
* ``output``: the name of the file or folder it writes (in a results folder);
* :meth:`Stage.files`: the files the config refers to that it reads;
* :meth:`Stage.run`: ``run(cfg, inputs, output, ctx) -> Summary``, a typed, frozen
  dataclass (never a dict).

The CLI command of a stage and ``softnav run`` call the same object; the list of stages
exists once, in :mod:`softnav.stages` (``STAGES``). Runtime settings (workers, scheduler,
port, progress) come in a :class:`RunContext`, never from the config. Adding a stage is
one new module here plus a CLI command of a few lines (docs/architecture.md).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from softnav.config import Config, resolve_file
from softnav.errors import InputError
from softnav.hashing import content_hash, section_hashes

__all__ = ["RunContext", "Stage", "Summary"]


@dataclass(frozen=True)
class RunContext:
    """Runtime settings of a stage run (CLI flags, not config).

    Attributes
    ----------
    workers : int or None
        Local worker processes of a sweep (None: the cores).
    scheduler : str or None
        Dask scheduler address of a sweep.
    progress : bool or None
        Progress bar: True, False, or None (a bar on a terminal, plain lines otherwise).
    resume : bool
        A sweep continues its journal (``--resume``) or starts over (``--restart``).
    replace_stale : bool
        An existing output or journal made from another config is started over (``softnav
        run``, which has already decided the stage is stale) instead of refused (the CLI).
    base_dir : Path or None
        Folder of the config file: relative file names in the config are resolved here.
    port : str or None
        Serial port / pyserial URL of a robot (track, pump-sim); None: simulate.
    trajectory : Path or None
        CSV polyline replacing the configured trajectory (track).
    reset_fault : str or None
        A latched pump fault the operator names to clear before arming (track); never automatic.
    open_loop : bool
        Track in feedforward: the controller acts on its model's pose, not the tracker's
        (softnav.control.openloop).
    config_path : Path or None
        The config file the run was given (None: a config built in memory, e.g. a study's
        variant); ``calibrate`` names it as the ``extends:`` of its overlay.
    """

    workers: int | None = None
    scheduler: str | None = None
    progress: bool | None = False
    resume: bool = True
    replace_stale: bool = False
    base_dir: Path | None = None
    port: str | None = None
    trajectory: Path | None = None
    reset_fault: str | None = None
    open_loop: bool = False
    config_path: Path | None = None


@dataclass(frozen=True)
class Summary:
    """What a stage run produced; subclasses add typed fields and :meth:`line`."""

    output: Path

    def line(self) -> str:
        """One human-readable line (the CLI prints it)."""
        return f"-> {self.output}"

    @property
    def failed(self) -> bool:
        """True when the run finished but some of its work did not succeed (exit code 1).

        A summary that is failed, or whose ``status`` (where it has one) is not
        ``"completed"``, is never cached (:func:`softnav.stages.cache.completed`)."""
        return False


class Stage(ABC):
    """One stage: declarations plus :meth:`run`."""

    name: ClassVar[str]
    output: ClassVar[str]
    sections: ClassVar[tuple[str, ...]]
    inputs: ClassVar[tuple[str, ...]] = ()
    #: upstream stages it reads when the pipeline runs them, and does without otherwise
    #: (``report``: the open-loop run, the nominal model's runs, the calibration)
    optional_inputs: ClassVar[tuple[str, ...]] = ()
    #: run whenever a listed stage needs it (not named in pipeline files)
    implicit: ClassVar[bool] = False
    #: a config file inside this stage's output that the later stages of a pipeline run
    #: with (``calibrate``: ``calibrated.yaml``, the model fitted to the robot)
    config_output: ClassVar[str | None] = None

    def inputs_for(self, cfg: Config) -> tuple[str, ...]:
        """The upstream stages whose outputs this stage reads for ``cfg`` (default ``inputs``)."""
        return self.inputs

    def files(self, cfg: Config, base_dir: Path | None = None) -> dict[str, Path]:
        """``{config key: path}`` of the files named in the config that this stage reads."""
        return {}

    def key_sections(self, cfg: Config) -> dict[str, str]:
        """``{section: hash}`` of what the output depends on in the config."""
        return section_hashes(cfg, self.sections)

    def config_sha256(self, cfg: Config) -> str:
        """The ``config_sha256`` the output records: one hash of :meth:`key_sections`."""
        return content_hash(self.key_sections(cfg))

    @abstractmethod
    def run(self, cfg: Config, inputs: Mapping[str, Path], output: Path, ctx: RunContext) -> Summary:
        """Compute the output from ``cfg`` and the ``inputs`` ({stage name: path})."""

    def __repr__(self) -> str:
        return f"<stage {self.name}: {self.sections} + {self.inputs} -> {self.output}>"


def need(inputs: Mapping[str, Path], name: str, stage: str) -> Path:
    """The input ``name`` of a stage run, or an InputError naming what is missing."""
    try:
        return Path(inputs[name])
    except KeyError:
        raise InputError(f"stage {stage} needs the output of stage {name}") from None


def config_files(cfg: Config, keys: tuple[str, ...], base_dir: Path | None) -> dict[str, Path]:
    """The files of ``cfg.referenced_files()`` among ``keys``, resolved against ``base_dir``."""
    return {k: resolve_file(v, base_dir) for k, v in cfg.referenced_files().items() if k in keys}
