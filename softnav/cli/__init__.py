"""The softnav command line: parse -> load config -> call a stage. No numerics here.

Every command but ``run`` and ``study`` is a stage (:mod:`softnav.stages`, ``COMMANDS``)
and is generated from its declarations by :func:`stage_command`: ``softnav X CONFIG
[--INPUT PATH ...] [-o OUT] [options]`` calls ``X.run(cfg, inputs, output, ctx)`` as
``softnav run`` does, and exits alike (:data:`EXIT_CODES`).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import logging
import sys
import typing
from pathlib import Path
from typing import Any, cast

import typer

from softnav import __version__
from softnav.errors import SoftnavError
from softnav.io.files import check_output
from softnav.stages import COMMANDS
from softnav.stages.base import Flag, RunContext, Stage
from softnav.stages.cache import completed

#: the exit codes of every stage command (the ``--help`` epilog)
EXIT_CODES = (
    "Exit codes: 0 completed; 1 did not complete (unconverged points, a device fault, a stop "
    "before the end: the output is kept, never cached); 2 bad input (one line on stderr, "
    "nothing written); 130 Ctrl-C (the pump vented, the partial log kept)."
)

app = typer.Typer(
    name="softnav",
    help=(
        "FEM-based control of a fluidic soft manipulator for intracavitary navigation.\n\n"
        "Stages: mesh -> sweep -> lookup -> track -> report; `run` chains them with caching.\n\n"
        "Every command takes a config YAML first. A bad config, file or flag is one line on "
        "stderr (exit 2, before anything is written); progress bars go to stderr on a terminal; "
        "the last line on stdout is the summary."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def user_errors(fn):
    """Turn SoftnavError (bad input) into one line on stderr and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except SoftnavError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper


def _load(config: Path):
    from softnav.config import load_config

    return load_config(config)


def _out(path: Path, stage: Stage, option: str = "-o") -> Path:
    """An output path checked against what exists (a folder where a file goes, or the
    reverse) before any work starts; a stage's output is a folder when its name has no suffix."""
    return check_output(path, folder=not Path(stage.output).suffix, option=option)


def _announce(path: str) -> None:
    """A service's address on stdout (for scripts), how to stop it on stderr."""
    typer.echo(path)
    typer.echo(f"serving on {path}; Ctrl-C to stop", err=True)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(__version__)
        raise typer.Exit(0)


@app.callback()
def main(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details."),
    version: bool = typer.Option(
        False, "--version", help="Print the version and exit.", is_eager=True, callback=_print_version
    ),
) -> None:
    """The options before any command: ``-v`` logs progress details (INFO) to stderr;
    ``--version`` prints the version and exits."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


def _option(name: str, annotation: Any, flag: Flag) -> inspect.Parameter:
    """One keyword parameter of a generated command: ``flag`` as a typer.Option."""
    option = typer.Option(flag.default, *flag.names, help=flag.help)
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=annotation)


def _file(name: str, flag: Flag) -> inspect.Parameter:
    """A PATH parameter (an input or the output): optional unless the flag is required."""
    return _option(name, Path if flag.default is ... else Path | None, flag)


def _reflow(text: str) -> str:
    """``text`` with each paragraph on one line (the help wraps it to the terminal)."""
    return "\n\n".join(" ".join(p.split()) for p in inspect.cleandoc(text).split("\n\n"))


def stage_command(stage: Stage):
    """The command of ``stage``: ``CONFIG`` plus a flag per input, its output flag, its
    ``Options`` fields and its ``context_flags``, as the stage declares them; it runs the
    stage as ``softnav run`` does and exits with :data:`EXIT_CODES`."""
    option_types = typing.get_type_hints(stage.Options)
    context_types = typing.get_type_hints(RunContext)
    inputs = {f"in_{name}": name for name in stage.input_flags}
    config = typer.Argument(..., help=stage.config_help)
    params = [inspect.Parameter("config", inspect.Parameter.POSITIONAL_OR_KEYWORD, default=config, annotation=Path)]
    params += [_file(p, stage.input_flags[name]) for p, name in inputs.items()]
    params += [_file("output", stage.output_flag)] if stage.output_flag is not None else []
    params += [_option(f.name, option_types[f.name], f.metadata["flag"]) for f in dataclasses.fields(stage.Options)]
    params += [_option(k, context_types[k], flag) for k, flag in stage.context_flags.items()]

    @user_errors
    def command(config: Path, output: Path | None = None, **values: Any) -> None:
        cfg = _load(config)
        paths = {name: values.pop(p) for p, name in inputs.items()}
        if output is not None and stage.output_flag is not None:
            output = _out(output, stage, stage.output_flag.names[0])
        base = RunContext(base_dir=config.parent, config_path=config, progress=None, on_ready=_announce)
        ctx = stage.with_options(base, values)
        # output is None only where the stage's output flag is optional (view, solve) or absent
        # (pump-sim): their run takes Path | None
        summary = stage.run(cfg, {k: v for k, v in paths.items() if v is not None}, cast(Path, output), ctx)
        typer.echo(summary.line(), err=stage.summary_on_stderr)
        if not completed(summary):
            raise typer.Exit(130 if getattr(summary, "status", "") == "interrupted" else 1)

    command.__signature__ = inspect.Signature(params)
    command.__doc__ = _reflow(stage.command_help)
    return command


for _name, _stage in COMMANDS.items():  # a stage that states its own exit codes keeps them
    _epilog = None if "Exit codes" in _stage.command_help else EXIT_CODES
    app.command(_name, epilog=_epilog)(stage_command(_stage))


@app.command()
@user_errors
def run(
    pipeline: Path = typer.Argument(..., help="Pipeline YAML (name, config, stages, results)."),
    force: bool = typer.Option(False, "--force", help="Re-run every stage even if up to date."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="Dask scheduler address tcp://HOST:PORT (sweeps)."),
    workers: int | None = typer.Option(
        None, "--workers", help="Sweep worker processes (default: pipeline file, else cores)."
    ),
    results: Path | None = typer.Option(None, "--results", help="Results folder (default: the pipeline's results)."),
    check: Path | None = typer.Option(
        None, "--check", help="Reference stats.json: exit 1 if a statistic is outside its tolerance."
    ),
    status: bool = typer.Option(
        False, "--status", help="Run nothing: say for each stage whether it would run, and why (as `dvc status`)."
    ),
):
    """Run a pipeline of stages with caching (a stage whose config sections, inputs and
    versions are unchanged is skipped).

    A stage is cached only when it completed: Ctrl-C stops the whole run (exit 130) after
    the interrupted stage has vented and kept its partial log; a partial stage (unconverged
    sweep points, unsettled probe points) stops it with exit 1. Either is re-run next time."""
    from softnav.pipeline.runner import check_against, read_reference, run_pipeline

    if status:
        _run_status(pipeline, results)
        return
    reference = read_reference(check) if check is not None else None
    done = run_pipeline(
        pipeline,
        force=force,
        scheduler=scheduler,
        workers=workers,
        results=results,
        progress=sys.stderr.isatty(),
        echo=typer.echo,
    )
    ran = [k for k, v in done.items() if v.status == "ran"]
    typer.echo(f"{pipeline}: {len(ran)} of {len(done)} stages ran" + (f" ({', '.join(ran)})" if ran else ""))
    if reference is not None:
        bad = check_against(done, reference)
        for line in bad:
            typer.echo(f"check: {line}", err=True)
        typer.echo(f"check against {check}: " + ("FAILED" if bad else "all statistics within tolerance"))
        if bad:
            raise typer.Exit(1)


def _run_status(pipeline: Path, results: Path | None) -> None:
    """``softnav run --status``: one line per stage, ``would run`` or ``up to date`` and why."""
    from softnav.pipeline.model import load_pipeline
    from softnav.pipeline.runner import load_pipeline_config, pipeline_status

    pipe, config_path, default_results = load_pipeline(pipeline)
    cfg = load_pipeline_config(config_path)
    rows = pipeline_status(cfg, pipe.stages, results or default_results, stage_options=pipe.options)
    width = max(len(r[0]) for r in rows)
    for name, state, why in rows:
        typer.echo(f"{name:<{width}}  {state:<10}  {why}")
    n = sum(r[1] != "up to date" for r in rows)
    typer.echo(f"{pipeline}: {n} of {len(rows)} stages would or may run")


@app.command()
@user_errors
def study(
    study_file: Path = typer.Argument(..., help="Study YAML (name, base, vary, mode, stages, results)."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="Dask scheduler address tcp://HOST:PORT."),
    workers: int | None = typer.Option(
        None, "--workers", help="Variants run at once on local processes (default: cores)."
    ),
    force: bool = typer.Option(False, "--force", help="Re-run every stage of every variant."),
):
    """Run a parameter study over cached stages; writes study.csv, study.md and study.png."""
    from softnav.pipeline.study import run_study

    rows, out = run_study(study_file, workers=workers, scheduler=scheduler, force=force, echo=typer.echo)
    failed = [r["variant"] for r in rows if r["status"] != "ok"]
    typer.echo(f"{study_file}: {len(rows) - len(failed)} of {len(rows)} variants ok -> {out}/study.csv, study.md")
    if failed:
        raise typer.Exit(1)
