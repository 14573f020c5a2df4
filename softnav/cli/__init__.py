"""The softnav command line: parse -> load config -> call a stage. No numerics here."""

from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path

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
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper


def _load(config: Path):
    from softnav.config import load_config

    return load_config(config)


def _out(path: Path, stage=None, folder: bool = False, option: str = "-o") -> Path:
    """An output path checked against what exists (a folder where a file goes, or the
    reverse) before any work starts; a stage's output is a folder when its name has no suffix."""
    from softnav.io.files import check_output

    return check_output(path, folder=folder if stage is None else not Path(stage.output).suffix, option=option)


def _ctx(config: Path, **kw):
    from softnav.stages.base import RunContext

    return RunContext(base_dir=config.parent, config_path=config, **kw)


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
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )


@app.command()
@user_errors
def mesh(
    config: Path = typer.Argument(..., help="Config YAML (robot: geometry, divisions, material, wrapping)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder: mesh.h5, mesh.vtu, mesh_summary.json."),
):
    """Build the all-hexahedral mesh of the N-chamber actuator plus the wrapping trusses."""
    from softnav.stages import MESH

    cfg = _load(config)
    typer.echo(MESH.run(cfg, {}, _out(output, MESH), _ctx(config)).line())


@app.command()
@user_errors
def solve(
    config: Path = typer.Argument(..., help="Config YAML."),
    pressure: str = typer.Option(..., "--pressure", "-p", help="Chamber pressures in kPa, comma separated: P1,P2,P3."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    vtu: Path | None = typer.Option(None, "--vtu", help="Write the deformed mesh (VTU) here."),
    rom: Path | None = typer.Option(None, "--rom", help="Solve this reduced model (rom.h5 of `softnav rom`) instead."),
    full_residual: bool = typer.Option(
        False, "--full-residual", help="With --rom: the full model's residual at the reconstructed state."
    ),
):
    """Solve one quasi-static FEM case from rest; print the tip pose."""
    from softnav.errors import InputError
    from softnav.stages.solve import solve as solve_case

    cfg = _load(config)
    try:
        p = [float(v) for v in pressure.split(",")]
    except ValueError:
        raise InputError(f"--pressure {pressure!r}: expected comma-separated numbers in kPa") from None
    if vtu is not None:
        _out(vtu, option="--vtu")
    if rom is not None:
        _solve_rom(cfg, rom, p, as_json, vtu, full_residual)
        return
    res = solve_case(cfg, p)
    if vtu is not None and res.converged:
        from softnav.io.meshio_export import write_vtu

        write_vtu(vtu, res.model.mesh, res.model.u.copy())
    typer.echo(json.dumps(res.as_json()) if as_json else res.line())
    if not res.converged:
        raise typer.Exit(1)


@app.command()
@user_errors
def sweep(
    config: Path = typer.Argument(..., help="Config YAML (sweep: section)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output HDF5 file."),
    workers: int | None = typer.Option(None, "--workers", help="Local worker processes (default: cores)."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="Dask scheduler address tcp://HOST:PORT."),
    resume: bool = typer.Option(True, "--resume/--restart", help="Continue an interrupted sweep, or start over."),
):
    """Parallel, resumable FEM sweep over the pressure grid into HDF5.

    Each point starts from a converged neighbour (continuation with the tangent
    predictor). Finished points are journaled next to OUTPUT, so a killed sweep
    continues with --resume (the default); --restart discards them.
    """
    from softnav.stages import SWEEP

    cfg = _load(config)
    if workers is not None and workers < 0:
        _fail(f"--workers {workers}: must be 0 (in-process) or a positive number")
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        _fail(f"--scheduler {scheduler!r}: expected an address like tcp://HOST:PORT")
    ctx = _ctx(config, workers=workers, scheduler=scheduler, resume=resume, progress=None)
    summary = SWEEP.run(cfg, {}, _out(output, SWEEP), ctx)
    typer.echo(summary.line())
    if summary.failed:
        raise typer.Exit(1)


@app.command()
@user_errors
def lookup(
    config: Path = typer.Argument(..., help="Config YAML (cavity: sphere or STL/OBJ/PLY mesh)."),
    sweep_file: Path = typer.Option(..., "--sweep", help="sweep.h5 of the controller's model."),
    output: Path = typer.Option(..., "-o", "--output", help="Output lookup.h5 (the table F and targets s_i)."),
):
    """Targeting points: each sample's tip axis intersected with the cavity surface."""
    from softnav.stages import LOOKUP

    cfg = _load(config)
    typer.echo(LOOKUP.run(cfg, {"sweep": sweep_file}, _out(output, LOOKUP), _ctx(config)).line())


@app.command()
@user_errors
def calibrate(
    config: Path = typer.Argument(..., help="Config YAML (robot, solver and calibrate: sections)."),
    probe: Path = typer.Option(..., "--probe", help="probe.h5 of softnav probe."),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder (calibrated.yaml, calibration.json, fig7)."),
    progress: bool = typer.Option(True, "--progress/--quiet", help="One line per model evaluation on stderr."),
):
    """Fit the FEM model and the tracker registration to probe data (docs/calibration.md)."""
    from softnav.stages import CALIBRATE

    cfg = _load(config)
    out = _out(output, CALIBRATE)
    typer.echo(CALIBRATE.run(cfg, {"probe": probe}, out, _ctx(config, progress=progress)).line())


@app.command()
@user_errors
def track(
    config: Path = typer.Argument(..., help="Config YAML (trajectory, controller, plant, track)."),
    lookup_file: Path = typer.Option(..., "--lookup", help="lookup.h5 of the controller's model."),
    output: Path = typer.Option(..., "-o", "--output", help="Output track.h5."),
    truth: Path | None = typer.Option(
        None,
        "--truth",
        help="Truth sweep of the simulated robot (default: computed for the plant config, cached beside -o).",
    ),
    port: str | None = typer.Option(
        None, "--port", help="Serial port / URL of the robot (default: simulate on a pty)."
    ),
    trajectory: Path | None = typer.Option(None, "--trajectory", help="CSV x,y,z (mm) replacing the configured path."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    reset_fault: str | None = typer.Option(
        None,
        "--reset-fault",
        help="Clear this latched pump fault (e.g. WATCHDOG) before arming; never done automatically.",
    ),
    open_loop: bool = typer.Option(
        False, "--open-loop", help="Feedforward: command the model's inverse, no tracker feedback (docs/probe.md)."
    ),
    rom: Path | None = typer.Option(
        None, "--rom", help="rom.h5 of the controller's model (`softnav rom`): needed by controller.jacobian: online."
    ),
    truth_rom: Path | None = typer.Option(
        None,
        "--truth-rom",
        help="rom.h5 of the simulated robot with plant.model: rom (default: built from its truth sweep, beside -o).",
    ),
):
    """Closed-loop figure-eight tracking against the simulated robot over the pump protocol.

    Exit codes: 0 completed; 1 stopped by the device or the link (fault, reset, dead link);
    2 bad input or a busy device; 3 stopped on a bad tracker reading (stale, jump, NaN,
    frozen, clock jump, away from the model) or a lasting tracking error;
    130 Ctrl-C. Every stop vents the pump and keeps the log (``*.aborted.h5``)."""
    from softnav.stages import TRACK
    from softnav.stages.track import TrackAborted

    cfg = _load(config)
    inputs = {"lookup": lookup_file} | ({"truth": truth} if truth is not None else {})
    inputs |= ({"rom": rom} if rom is not None else {}) | ({"truth_rom": truth_rom} if truth_rom is not None else {})
    ctx = _ctx(
        config, port=port, trajectory=trajectory, progress=progress, reset_fault=reset_fault, open_loop=open_loop
    )
    try:
        summary = TRACK.run(cfg, inputs, _out(output, TRACK), ctx)
    except TrackAborted as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(exc.exit_code) from None
    typer.echo(summary.line())
    if summary.status == "interrupted":
        raise typer.Exit(130)


@app.command()
@user_errors
def probe(
    config: Path = typer.Argument(..., help="Config YAML (robot, plant, probe, track)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output probe.h5."),
    truth: Path | None = typer.Option(
        None,
        "--truth",
        help="Truth sweep of the simulated robot (default: computed for the plant config, cached beside -o).",
    ),
    port: str | None = typer.Option(
        None, "--port", help="Serial port / URL of the robot (default: simulate in-process)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
):
    """Calibration run: a space-filling design over [0, u_max]^N, each point held until the
    tip pose settles (docs/probe.md). Exit codes: 0 completed; 1 stopped early (Ctrl-C, a
    device fault, a bad tracker reading: the pump is vented and the partial log written to
    ``*.aborted.h5``); 2 bad input."""
    from softnav.stages import PROBE
    from softnav.stages.probe import ProbeAborted

    cfg = _load(config)
    inputs = {"truth": truth} if truth is not None else {}
    try:
        summary = PROBE.run(cfg, inputs, _out(output, PROBE), _ctx(config, port=port, progress=progress))
    except ProbeAborted as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(exc.exit_code) from None
    typer.echo(summary.line())


@app.command(name="pump-sim")
@user_errors
def pump_sim(
    config: Path = typer.Argument(..., help="Config YAML (robot, plant)."),
    port: str | None = typer.Option(None, "--port", help="Serve this port instead of a new pty."),
    truth: Path | None = typer.Option(None, "--truth", help="Truth sweep (default: computed, cached here)."),
):
    """Serve the simulated pump and tracker on a pseudo-terminal (prints its path) or a port."""
    from softnav.stages.pump_sim import serve

    cfg = _load(config)

    def ready(path: str) -> None:
        typer.echo(path)
        typer.echo("serving pump 0x01 and tracker 0x02; Ctrl-C to stop", err=True)

    summary = serve(cfg, truth_path=truth, ctx=_ctx(config, port=port), on_ready=ready)
    typer.echo(summary.line(), err=True)


@app.command()
@user_errors
def report(
    config: Path = typer.Argument(..., help="Config YAML (the one the sweep and the track run used)."),
    sweep_file: Path = typer.Option(..., "--sweep", help="sweep.h5 (Fig. 6 angle maps, Fig. 7 shapes)."),
    track_file: Path = typer.Option(..., "--track", help="track.h5 of a run (Figs. 8, 9 and the statistics)."),
    output: Path = typer.Option(..., "-o", "--output", help="Output folder: PNG + PDF figures, stats.json, stats.md."),
    open_loop: Path | None = typer.Option(
        None, "--open-loop-track", help="track.h5 of the open-loop run of the same table (track --open-loop)."
    ),
    nominal: Path | None = typer.Option(
        None, "--nominal", help="Folder of the nominal model's runs (track.h5, track_open.h5; stage nominal)."
    ),
    calibration: Path | None = typer.Option(
        None, "--calibration", help="Output folder of softnav calibrate: the track is then the calibrated model's."
    ),
):
    """The paper's figures 6-9 and error statistics; with the optional runs, the nominal and
    calibrated model, open and closed loop, side by side (stats.json ``closed_loop_nominal``,
    ``open_loop_nominal``, ``closed_loop_calibrated``, ``open_loop_calibrated``; fig_models)."""
    from softnav.stages import REPORT

    inputs = {"sweep": sweep_file, "track": track_file}
    extra = {"open_loop": open_loop, "nominal": nominal, "calibrate": calibration}
    inputs |= {k: v for k, v in extra.items() if v is not None}
    cfg = _load(config)
    typer.echo(REPORT.run(cfg, inputs, _out(output, REPORT), _ctx(config)).line())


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
    rows = pipeline_status(load_pipeline_config(config_path), pipe.stages, results or default_results)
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


@app.command()
@user_errors
def view(
    config: Path = typer.Argument(..., help="Config YAML of the run (robot, cavity, view)."),
    track_file: Path = typer.Option(..., "--track", help="track.h5 (or teleop.h5) of the run."),
    sweep_file: Path | None = typer.Option(
        None, "--sweep", help="sweep.h5 with stored displacements (the deformed body); without: an arc body."
    ),
    output: Path | None = typer.Option(None, "-o", "--output", help="OUT.mp4 / .gif (the run) or OUT.png (a frame)."),
    time_s: float | None = typer.Option(None, "--time", help="Time (s) of the frame for a .png (default 0)."),
    pvd: Path | None = typer.Option(None, "--pvd", help="Also write a ParaView time series into this folder."),
    fps: float | None = typer.Option(None, "--fps", help="Frames per second (default: one frame per logged step)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
):
    """Watch a run: virtual camera view, the deformed body in the cavity, the error trace."""
    from softnav.stages import VIEW

    if fps is not None and not fps > 0:
        _fail(f"--fps {fps}: must be > 0")
    inputs = {"track": track_file} | ({"sweep": sweep_file} if sweep_file is not None else {})
    ctx = _ctx(config, progress=progress and sys.stderr.isatty())
    cfg = _load(config)
    output = None if output is None else _out(output, VIEW)
    pvd = None if pvd is None else _out(pvd, folder=True, option="--pvd")
    typer.echo(VIEW.run(cfg, inputs, output, ctx, time_s=time_s, pvd=pvd, fps=fps).line())


@app.command()
@user_errors
def teleop(
    config: Path = typer.Argument(..., help="Config YAML (controller, plant, track, teleop)."),
    lookup_file: Path = typer.Option(..., "--lookup", help="lookup.h5 of the controller's model."),
    source: str = typer.Option(..., "--input", help="gamepad, keyboard (window arrows) or CSV time_s,dx,dy."),
    output: Path = typer.Option(..., "-o", "--output", help="Output teleop.h5."),
    port: str | None = typer.Option(None, "--port", help="Serial port / URL of the robot (default: simulate)."),
    truth: Path | None = typer.Option(None, "--truth", help="Truth sweep of the simulated robot (default: computed)."),
    window: bool = typer.Option(True, "--window/--no-window", help="Live camera window (when a display exists)."),
    progress: bool = typer.Option(False, "--progress/--no-progress", help="Show a progress bar."),
):
    """Tele-operate the robot: the stick moves the pointing point in the virtual camera image."""
    from softnav.stages import TELEOP
    from softnav.stages.teleop import TeleopAborted

    inputs = {"lookup": lookup_file} | ({"truth": truth} if truth is not None else {})
    ctx = _ctx(config, port=port, progress=progress)
    try:
        cfg = _load(config)
        summary = TELEOP.run(cfg, inputs, _out(output, TELEOP), ctx, source=source, window=window)
    except TeleopAborted as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(exc.exit_code) from None
    typer.echo(summary.line())
    if summary.status == "interrupted":
        raise typer.Exit(130)


def _solve_rom(cfg, rom: Path, p: list, as_json: bool, vtu: Path | None, full_residual: bool) -> None:
    """``softnav solve --rom``: the reduced model's solve (softnav.stages.rom.rom_solve)."""
    from softnav.stages.rom import rom_solve

    res = rom_solve(cfg, rom, p, full_residual=full_residual)
    if vtu is not None and res.converged:
        from softnav.io.meshio_export import write_vtu
        from softnav.stages.rom import load_rom

        reduced, model, _ = load_rom(cfg, rom)
        write_vtu(vtu, model.mesh, reduced.displacement(res.result.q))
    typer.echo(json.dumps(res.as_json()) if as_json else res.line())
    if not res.converged:
        raise typer.Exit(1)


@app.command("rom")
@user_errors
def rom_command(
    config: Path = typer.Argument(..., help="Config YAML (robot, solver, sweep and rom: sections)."),
    sweep_file: Path = typer.Option(..., "--sweep", help="sweep.h5 of this config with displacement snapshots."),
    output: Path = typer.Option(..., "-o", "--output", help="Output rom.h5 (the reduced model)."),
):
    """Reduced model of the FEM model from a sweep's snapshots: local bases on a lattice of
    full FEM states, ECSW per box (docs/rom.md)."""
    from softnav.stages import ROM

    cfg = _load(config)
    typer.echo(ROM.run(cfg, {"sweep": sweep_file}, _out(output, ROM), _ctx(config, progress=None)).line())
