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
* ``Options``: a frozen dataclass of the stage's own options (``softnav view --fps``),
  each field declared with :func:`option` (its flags and help); they reach :meth:`Stage.run`
  in ``ctx.options`` (:meth:`Stage.options_in`), from the command's flags or a pipeline
  file's ``options: {view: {fps: 10}}`` (:meth:`Stage.parse_options`);
* the command line of the stage: ``config_help``, ``input_flags`` (a :class:`Flag` per
  input stage), ``output_flag`` and ``context_flags`` (a :class:`Flag` per
  :class:`RunContext` setting the command exposes: ``--workers``, ``--port``, ...);
* :meth:`Stage.run`: ``run(cfg, inputs, output, ctx) -> Summary``, a typed, frozen
  dataclass (never a dict).

The command ``softnav <stage>`` is generated from these declarations (softnav.cli), so it
and ``softnav run`` call the same object with the same exit codes; the list of stages
exists once, in :mod:`softnav.stages` (``STAGES``, plus the commands ``COMMANDS`` that are
no pipeline stage). Runtime settings (workers, scheduler, port, progress) come in a
:class:`RunContext`, never from the config. Adding a stage is one new module here
(docs/architecture.md).
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar

from pydantic import TypeAdapter, ValidationError

from softnav.config import Config, resolve_file
from softnav.errors import InputError
from softnav.hashing import content_hash, file_hash, section_hashes

__all__ = ["Flag", "NoOptions", "RunContext", "Stage", "Summary", "flags", "option"]


@dataclass(frozen=True)
class Flag:
    """One flag of a stage's command.

    Attributes
    ----------
    names : tuple of str
        As Click spells them: ``("--sweep",)``, ``("-o", "--output")``,
        ``("--progress/--no-progress",)``.
    help : str
    default : object
        The value without the flag; ``...`` (Ellipsis): the flag is required.
    """

    names: tuple[str, ...]
    help: str
    default: Any = None


def flags(**named: Flag) -> Mapping[str, Flag]:
    """``{name: flag}``, read-only: a stage's ``input_flags`` or ``context_flags``."""
    return MappingProxyType(named)


def option(*names: str, help: str, default: Any = MISSING, required: bool = False) -> Any:
    """A field of a stage's ``Options`` with its command-line flag: ``fps: float | None =
    option("--fps", help="...", default=None)``. Without ``default`` the field has none (the
    stage cannot run without it); ``required`` makes the flag required on the command line."""
    flag = Flag(names, help, ... if required or default is MISSING else default)
    return field(default=default, metadata={"flag": flag})


@dataclass(frozen=True)
class NoOptions:
    """The options of a stage that has none."""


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
    options : object or None
        The stage's ``Options`` (:meth:`Stage.options_in`; None: their defaults).
    on_ready : callable or None
        Called with the address a service serves on, once it does (pump-sim's device path;
        the CLI prints it on stdout, for scripts).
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
    options: Any = None
    on_ready: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 0:
            raise InputError(f"--workers {self.workers}: must be 0 (in-process) or a positive number")
        if self.scheduler is not None and not self.scheduler.startswith(SCHEDULER_SCHEMES):
            raise InputError(f"--scheduler {self.scheduler!r}: expected an address like tcp://HOST:PORT")


#: the address schemes of a Dask scheduler
SCHEDULER_SCHEMES = ("tcp://", "tls://", "inproc://", "ucx://")


@dataclass(frozen=True)
class Summary:
    """What a stage run produced; subclasses add typed fields and :meth:`line`.

    ``output`` is None for a command that wrote no file (``solve`` without ``--vtu``,
    ``pump-sim``)."""

    output: Path | None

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

    #: the stage's own options (a frozen dataclass of :func:`option` fields)
    Options: ClassVar[type] = NoOptions
    #: the command line: ``softnav <command> CONFIG [input flags] [output flag] [options]``
    command: ClassVar[str | None] = None  # default: the name, "_" -> "-"
    #: the command's help (its first line is the summary ``softnav --help`` lists)
    command_help: ClassVar[str] = ""
    config_help: ClassVar[str] = "Config YAML."
    #: {input stage: its flag}; a flag with default None is optional on the command line
    input_flags: ClassVar[Mapping[str, Flag]] = flags()
    #: the output's flag (None: the command writes no output)
    output_flag: ClassVar[Flag | None] = Flag(("-o", "--output"), "Output.", ...)
    #: {RunContext setting: its flag} that the command exposes
    context_flags: ClassVar[Mapping[str, Flag]] = flags()
    #: the summary line goes to stderr (the command's stdout is its data: pump-sim's path)
    summary_on_stderr: ClassVar[bool] = False

    def options_in(self, ctx: RunContext) -> Any:
        """The stage's options in ``ctx``: the defaults of ``Options`` when ``ctx`` carries
        none, or another stage's (a stage run inside another: nominal's sweep, track's truth)."""
        if isinstance(ctx.options, self.Options):
            return ctx.options
        try:
            return self.Options()
        except TypeError:  # a required option (solve --pressure)
            raise InputError(f"stage {self.name} needs its options (ctx.options: {self.Options.__name__})") from None

    def parse_options(self, values: Mapping[str, Any]) -> dict[str, Any]:
        """``values`` (a pipeline file's ``options: {stage: {...}}``, JSON-like) checked
        strictly against ``Options`` (no coercion between strings, numbers and booleans;
        a string may name a Path) and typed; a ValueError names the key."""
        known = [f.name for f in fields(self.Options)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(
                f"{unknown[0]}: not an option of stage {self.name} (options: {', '.join(known) or 'none'})"
            )
        try:
            typed: Any = TypeAdapter(self.Options).validate_json(json.dumps(dict(values)), strict=True)
        except ValidationError as err:
            e = err.errors()[0]
            loc, value = ".".join(str(p) for p in e["loc"]), e.get("input")
            # a rule of the whole (__post_init__) names its flag and value itself
            where = f"{loc} = {value!r}: " if loc and not isinstance(value, dict) else ""
            raise ValueError(where + e["msg"].removeprefix("Value error, ")) from None
        return {k: getattr(typed, k) for k in values}

    def with_options(self, ctx: RunContext, values: Mapping[str, Any]) -> RunContext:
        """``ctx`` for a run of this stage: its ``Options`` from ``values`` (typed; the
        defaults for the rest), and the :class:`RunContext` settings of ``context_flags``
        among ``values`` set (the command's ``--port``, ``--workers``, ...)."""
        own = {f.name: values[f.name] for f in fields(self.Options) if f.name in values}
        settings = {k: values[k] for k in self.context_flags if k in values}
        return replace(ctx, options=self.Options(**own), **settings)

    def options_key(self, ctx: RunContext) -> dict[str, str]:
        """``{"options": hash}`` of the options in ``ctx`` that differ from their defaults (a
        file by its content): part of the cache key; {} when all are the defaults."""
        opts = self.options_in(ctx)
        values = {f.name: getattr(opts, f.name) for f in fields(opts) if getattr(opts, f.name) != f.default}
        if not values:
            return {}
        return {
            "options": content_hash(
                {k: file_hash(v) if isinstance(v, Path) and v.is_file() else str(v) for k, v in values.items()}
            )
        }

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
