"""One contract: every command is a stage (``run(cfg, inputs, output, ctx) -> Summary``), its
command line generated from the stage's declarations, with the flags, defaults and help of
the hand-written commands it replaced, and ``softnav X`` exiting as stage X does under
``softnav run`` (softnav.stages.cache.run_cached)."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from softnav.cli import app, stage_command
from softnav.errors import SoftnavError
from softnav.stages import COMMANDS, STAGES, VIEW
from softnav.stages.base import Flag, RunContext, Stage, Summary, flags, option
from softnav.stages.cache import run_cached, stage_key

ROOT = Path(__file__).resolve().parents[2]
CI = ROOT / "configs" / "ci.yaml"

# The interface of the hand-written commands this builder replaced (softnav 0.2.0):
# {command: {flag: default}}, "REQ" for a required one.
HAND_WRITTEN = {
    "mesh": {"-o/--output": "REQ"},
    "solve": {
        "--pressure/-p": "REQ",
        "--json": False,
        "--vtu": None,
        "--rom": None,
        "--table": None,
        "--full-residual": False,
        "--tip-force": "",
        "--contact": False,
    },
    "sweep": {"-o/--output": "REQ", "--workers": None, "--scheduler": None, "--resume/--restart": True},
    "lookup": {"--sweep": "REQ", "-o/--output": "REQ"},
    "calibrate": {"--probe": "REQ", "-o/--output": "REQ", "--progress/--quiet": True},
    "track": {
        "--lookup": "REQ",
        "-o/--output": "REQ",
        "--truth": None,
        "--port": None,
        "--trajectory": None,
        "--progress/--no-progress": True,
        "--reset-fault": None,
        "--open-loop": False,
        "--rom": None,
        "--truth-rom": None,
        "--tracker": None,
        "--publish-igtl": None,
    },
    "probe": {
        "-o/--output": "REQ",
        "--truth": None,
        "--port": None,
        "--progress/--no-progress": True,
        "--tracker": None,
        "--publish-igtl": None,
    },
    "pump-sim": {"--port": None, "--truth": None, "--igtl-port": None},
    "report": {
        "--sweep": "REQ",
        "--track": "REQ",
        "-o/--output": "REQ",
        "--open-loop-track": None,
        "--nominal": None,
        "--calibration": None,
    },
    "view": {
        "--track": "REQ",
        "--sweep": None,
        "-o/--output": None,
        "--time": None,
        "--pvd": None,
        "--fps": None,
        "--progress/--no-progress": True,
    },
    "teleop": {
        "--lookup": "REQ",
        "--input": "REQ",
        "-o/--output": "REQ",
        "--port": None,
        "--truth": None,
        "--window/--no-window": True,
        "--progress/--no-progress": False,
        "--tracker": None,
        "--publish-igtl": None,
    },
    "rom": {"--sweep": "REQ", "-o/--output": "REQ"},
}


def _flags(cmd) -> dict:
    out = {}
    for p in cmd.params:  # typer's click classes: by their kind, not isinstance
        if p.param_type_name == "option" and p.name != "help":
            out["/".join(p.opts + p.secondary_opts)] = "REQ" if p.required else p.default
    return out


def test_every_command_is_a_stage_of_the_one_interface():
    """The same run signature for all (no keyword arguments `softnav run` cannot pass), and
    a Summary from each (solve, pump-sim included)."""
    from softnav.stages.pump_sim import PumpSimSummary
    from softnav.stages.solve import SolveSummary

    assert set(COMMANDS) == set(HAND_WRITTEN)
    for name, stage in COMMANDS.items():
        assert isinstance(stage, Stage), name
        params = list(inspect.signature(type(stage).run).parameters)
        assert params == ["self", "cfg", "inputs", "output", "ctx"], (name, params)
    assert issubclass(SolveSummary, Summary) and issubclass(PumpSimSummary, Summary)


def test_generated_commands_keep_the_hand_written_flags():
    cli = typer.main.get_command(app)
    for name, expected in HAND_WRITTEN.items():
        cmd = cli.commands[name]  # type: ignore[attr-defined]
        assert _flags(cmd) == expected, name
        assert [p.name for p in cmd.params if p.param_type_name == "argument"] == ["config"], name
        res = CliRunner().invoke(app, [name, "--help"])
        assert res.exit_code == 0 and (COMMANDS[name].command_help.split()[0] in res.output), name
    main_help = CliRunner().invoke(app, ["--help"]).output
    assert "one" in main_help and "line on stderr" in main_help and "progress bars" in main_help


# a stage of the contract for the builder alone: its summary's status is an option
@dataclass(frozen=True)
class _Options:
    outcome: str = option("--outcome", help="completed, interrupted, partial or fault.", default="completed")
    level: float = option("--level", help="A number.", default=1.0)


@dataclass(frozen=True)
class _Summary(Summary):
    status: str
    level: float
    partial: bool = False

    @property
    def failed(self) -> bool:
        return self.partial

    def line(self) -> str:
        return f"{self.status} at {self.level!r} -> {self.output}"


class _Fault(SoftnavError):
    exit_code = 3


class _Echo(Stage):
    name, output, sections, inputs = "echo", "echo.txt", ("robot",), ("sweep",)
    Options = _Options
    command_help = "Echo a level."
    input_flags = flags(sweep=Flag(("--sweep",), "A sweep.", ...))
    output_flag = Flag(("-o", "--output"), "Output file.", ...)
    context_flags = flags(port=Flag(("--port",), "A port."))

    def run(self, cfg, inputs, output, ctx):
        opts = self.options_in(ctx)
        if opts.outcome == "fault":
            raise _Fault("the device refused")
        Path(output).write_text(f"{opts.level} {inputs['sweep'].name} {ctx.port}")
        status = "interrupted" if opts.outcome == "interrupted" else "completed"
        return _Summary(Path(output), status, opts.level, partial=opts.outcome == "partial")


@pytest.mark.parametrize("outcome, code", [("completed", 0), ("partial", 1), ("interrupted", 130), ("fault", 3)])
def test_a_command_exits_as_its_stage_under_the_cache(tmp_path, ci_config, outcome, code):
    cli = typer.Typer()
    cli.callback()(lambda: None)
    cli.command("echo")(stage_command(_Echo()))
    sweep, out = tmp_path / "sweep.h5", tmp_path / "echo.txt"
    sweep.write_text("x")
    args = ["echo", str(CI), "--sweep", str(sweep), "-o", str(out), "--outcome", outcome, "--level", "2.5"]
    res = CliRunner().invoke(cli, [*args, "--port", "loop://"])
    assert res.exit_code == code, res.output
    if outcome != "fault":
        assert out.read_text() == "2.5 sweep.h5 loop://"  # typed options, the input, the context flag
        assert f"{'interrupted' if outcome == 'interrupted' else 'completed'} at 2.5" in res.output
    else:
        assert res.output.strip().splitlines() == ["error: the device refused"]
    stage = _Echo()
    ctx = stage.with_options(RunContext(), {"outcome": outcome, "level": 2.5})
    if code == 0:
        assert run_cached(stage, ci_config, {"sweep": sweep}, out, ctx, echo=lambda s: None).status == "ran"
    else:
        with pytest.raises(SoftnavError) as err:
            run_cached(stage, ci_config, {"sweep": sweep}, out, ctx, echo=lambda s: None)
        assert err.value.exit_code == code
    # a missing required input flag is a usage error: exit 2 before anything runs
    assert CliRunner().invoke(cli, ["echo", str(CI), "-o", str(tmp_path / "n.txt")]).exit_code == 2
    assert not (tmp_path / "n.txt").exists()


def test_stage_options_from_a_pipeline_are_strict_and_in_the_key(tmp_path, ci_config):
    assert VIEW.parse_options({"fps": 10, "pvd": "pv"}) == {"fps": 10.0, "pvd": Path("pv")}
    for values, message in (
        ({"fps": "10"}, "fps = '10'"),
        ({"time_s": True}, "time_s = True"),
        ({"fps": 0}, "--fps 0.0: must be > 0"),
        ({"fsp": 1}, "fsp: not an option of stage view"),
    ):
        with pytest.raises(ValueError, match=message):
            VIEW.parse_options(values)
    sweep = tmp_path / "sweep.h5"
    sweep.write_text("x")
    inputs = {"sweep": sweep, "track": sweep}
    plain = stage_key(VIEW, ci_config, inputs)
    defaults = stage_key(VIEW, ci_config, inputs, ctx=VIEW.with_options(RunContext(), {}))
    fast = stage_key(VIEW, ci_config, inputs, ctx=VIEW.with_options(RunContext(), {"fps": 10.0}))
    assert defaults.key == plain.key  # the defaults keep the stamps made before options existed
    assert fast.key != plain.key and "options" in fast.sections


def test_a_pipeline_file_gives_a_stage_its_options(tmp_path):
    from softnav.errors import ConfigError
    from softnav.pipeline.model import load_pipeline

    (tmp_path / "c.yaml").write_text(CI.read_text())
    path = tmp_path / "p.yaml"
    path.write_text("name: p\nconfig: c.yaml\nstages: [track, view]\noptions: {view: {fps: 10}}\n")
    pipe, _, _ = load_pipeline(path)
    assert pipe.options == {"view": {"fps": 10.0}}
    for doc, message in (
        ("stages: [track]\noptions: {view: {fps: 10}}", "view: options of a stage the pipeline does not run"),
        ("stages: [view]\noptions: {view: {fps: '10'}}", "options.view.fps = '10': Input should be a valid number"),
        ("stages: [track]\noptions: {track: {port: x}}", "port: not an option of stage track"),
    ):
        path.write_text(f"name: p\nconfig: c.yaml\n{doc}\n")
        with pytest.raises(ConfigError, match=message):
            load_pipeline(path)
    assert all(s.Options is not None for s in STAGES.values())
