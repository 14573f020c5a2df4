"""The softnav command line: parse -> load config -> call a stage. No numerics here."""

from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path
from typing import Optional

import typer

from softnav import __version__
from softnav.errors import SoftnavError

app = typer.Typer(
    name="softnav",
    help=(
        "FEM-based control of a fluidic soft manipulator for intracavitary navigation.\n\n"
        "Stages: mesh -> sweep -> lookup -> track -> report; `run` chains them with caching."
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
            _fail(str(exc))
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130)

    return wrapper


def _not_yet(stage: str, issue: int):
    _fail(f"`softnav {stage}` is not implemented yet (tracked in issue #{issue}); nothing was run")


@app.callback()
def main(
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details."),
    version: bool = typer.Option(False, "--version", help="Print the version and exit."),
):
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if version:
        typer.echo(__version__)
        raise typer.Exit(0)


@app.command()
@user_errors
def mesh(
    config: Path = typer.Argument(..., help="Config YAML (robot: geometry, divisions, material, wrapping)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder: mesh.h5, mesh.vtu, mesh_summary.json."),
):
    """Build the all-hexahedral mesh of the N-chamber actuator plus the wrapping trusses."""
    from softnav.config import load_config
    from softnav.stages import mesh_stage

    cfg = load_config(config)
    info = mesh_stage.run(cfg, output)
    typer.echo(
        f"{cfg.name}: {info['hexahedra']} hexahedra, {info['trusses']} trusses, {info['nodes']} nodes; "
        f"min scaled Jacobian {info['min_scaled_jacobian']:.3f}; volume error {100 * info['volume_error']:+.2f}% "
        f"vs exact geometry -> {output}/mesh.h5, {output}/mesh.vtu"
    )


@app.command()
@user_errors
def solve(
    config: Path = typer.Argument(..., help="Config YAML."),
    pressure: str = typer.Option(..., "--pressure", "-p", help="Chamber pressures in kPa, comma separated: P1,P2,P3."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    vtu: Optional[Path] = typer.Option(None, "--vtu", help="Write the deformed mesh (VTU) here."),
):
    """Solve one quasi-static FEM case from rest; print the tip pose."""
    from softnav.config import load_config
    from softnav.errors import InputError
    from softnav.stages import solve_stage

    cfg = load_config(config)
    try:
        p = [float(v) for v in pressure.split(",")]
    except ValueError:
        raise InputError(f"--pressure {pressure!r}: expected comma-separated numbers in kPa") from None
    res, model = solve_stage.run(cfg, p)
    out = solve_stage.result_json(cfg, res)
    if vtu is not None and res.converged:
        from softnav.io.meshio_export import write_vtu

        write_vtu(vtu, model.mesh, model.u.copy())
    if as_json:
        typer.echo(json.dumps(out))
    elif res.converged:
        typer.echo(
            f"tip {[round(v, 3) for v in out['tip_position_mm']]} mm, axis {[round(v, 4) for v in out['tip_axis']]}, "
            f"bending {out['bending_angle_deg']:.2f} deg, steering {out['steering_angle_deg']:.2f} deg "
            f"({res.newton_iterations} Newton iterations, {res.seconds:.2f} s)"
        )
    else:
        typer.echo(f"NOT CONVERGED: {res.message}; residual {res.residual:.3g}")
    if not res.converged:
        raise typer.Exit(1)


@app.command()
@user_errors
def sweep(
    config: Path = typer.Argument(..., help="Config YAML (sweep: section)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output HDF5 file."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Local worker processes (default: cores)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Dask scheduler address tcp://HOST:PORT."),
    resume: bool = typer.Option(True, "--resume/--restart", help="Continue an interrupted sweep, or start over."),
):
    """Parallel, resumable FEM sweep over the pressure grid into HDF5."""
    _not_yet("sweep", 3)


@app.command()
@user_errors
def lookup(
    config: Path = typer.Argument(...),
    sweep_file: Path = typer.Option(..., "--sweep"),
    output: Path = typer.Option(..., "-o", "--output"),
):
    """Targeting points: each sample's tip axis intersected with the cavity surface."""
    _not_yet("lookup", 4)


@app.command()
@user_errors
def track(
    config: Path = typer.Argument(...),
    lookup_file: Path = typer.Option(..., "--lookup"),
    output: Path = typer.Option(..., "-o", "--output"),
    port: Optional[str] = typer.Option(None, "--port"),
    trajectory: Optional[Path] = typer.Option(None, "--trajectory"),
):
    """Closed-loop figure-eight tracking against the simulated robot over the pump protocol."""
    _not_yet("track", 5)


@app.command(name="pump-sim")
@user_errors
def pump_sim(config: Path = typer.Argument(...), port: Optional[str] = typer.Option(None, "--port")):
    """Serve the simulated pump and tracker on a pseudo-terminal (prints its path) or a port."""
    _not_yet("pump-sim", 5)


@app.command()
@user_errors
def report(
    config: Path = typer.Argument(...),
    sweep_file: Path = typer.Option(..., "--sweep"),
    track_file: Path = typer.Option(..., "--track"),
    output: Path = typer.Option(..., "-o", "--output"),
):
    """The paper's figures 6-9 and error statistics."""
    _not_yet("report", 6)


@app.command()
@user_errors
def run(pipeline: Path = typer.Argument(...), force: bool = typer.Option(False, "--force")):
    """Run a pipeline of stages with caching."""
    _not_yet("run", 6)


@app.command()
@user_errors
def study(study_file: Path = typer.Argument(...)):
    """Run a parameter study over cached stages."""
    _not_yet("study", 6)
