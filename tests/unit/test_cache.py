"""The stage cache never calls an out-of-date result current: interrupted, failed and partial
stages, versions in the key, ``softnav run --status``, and config overlays (``extends:``).

The stages are fast fakes with the real stages' declarations (tests/unit/test_pipeline.py);
the real interrupted track under ``softnav run`` is tests/integration/test_track.py's."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import load_config
from softnav.errors import ConfigError, Interrupted, StageIncomplete
from softnav.pipeline import runner as run_mod
from softnav.stages import STAGES
from softnav.stages import cache as cache_mod
from softnav.stages.base import Summary
from softnav.stages.cache import read_stamp
from tests.unit.test_pipeline import FakeStages, _fake_track, _write_pipeline

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class RunSummary(Summary):
    """A summary with a status, as track's and probe's."""

    status: str = "completed"


@dataclass(frozen=True)
class SweepLike(Summary):
    n_failed: int = 0

    @property
    def failed(self) -> bool:
        return self.n_failed > 0


class Scripted(FakeStages):
    """FakeStages whose track can be told to stop as the real one does on Ctrl-C (status
    "interrupted", the log written beside the old result as track.aborted.h5), whose sweep
    can come back partial, and whose stages can raise KeyboardInterrupt."""

    def __init__(self):
        super().__init__()
        self.interrupt_track = False
        self.partial_sweep = 0
        self.keyboard: set[str] = set()

    def registry(self):
        reg = super().registry()
        fakes = self

        def wrap(name, real):
            base = type(real)

            def run(self, cfg, inputs, output, ctx):
                if name in fakes.keyboard:
                    fakes.calls.append(name)
                    raise KeyboardInterrupt
                if name == "track" and fakes.interrupt_track:
                    fakes.calls.append(name)
                    aborted = Path(output).with_name("track.aborted.h5")
                    _fake_track(aborted, cfg.controller.gain)
                    return RunSummary(output=aborted, status="interrupted")
                reg[name].run(cfg, inputs, output, ctx)
                if name == "sweep":
                    return SweepLike(output=Path(output), n_failed=fakes.partial_sweep)
                return RunSummary(output=Path(output))

            return type(f"Scripted{base.__name__}", (base,), {"run": run})()

        return {k: wrap(k, v) for k, v in STAGES.items()}


def _cli(*args):
    res = CliRunner().invoke(app, list(map(str, args)))
    return res.exit_code, res.output.strip().splitlines()


@pytest.fixture
def scripted(monkeypatch):
    fake = Scripted()
    monkeypatch.setattr(run_mod, "default_registry", fake.registry)
    return fake


def _gain(value):
    return lambda c: c.setdefault("controller", {}).update(gain=value)


def test_an_interrupted_track_after_a_config_change_is_rerun_never_up_to_date(tmp_path, scripted):
    """The review's case: change the gain, Ctrl-C in track: the run stops with 130 (not 0,
    and the report does not run), the old track.h5 stays but loses its stamp, --status says
    track would run, and the next run re-runs it."""
    pipe = _write_pipeline(tmp_path)
    code, _ = _cli("run", pipe)
    assert code == 0
    track = tmp_path / "res" / "track.h5"
    old = track.read_bytes()
    assert read_stamp(track) is not None
    pipe = _write_pipeline(tmp_path, _gain(0.63))
    scripted.interrupt_track, scripted.calls = True, []
    code, lines = _cli("run", pipe)
    assert code == 130 and scripted.calls == ["track"]  # stopped: the report did not run
    assert "track did not complete" in lines[-1] and "not cached" in lines[-1]
    assert track.read_bytes() == old and read_stamp(track) is None
    assert (tmp_path / "res" / "track.aborted.h5").exists()
    code, lines = _cli("run", pipe, "--status")
    rows = {ln.split()[0]: ln for ln in lines[:-1]}
    assert code == 0 and "would run" in rows["track"] and "no stamp" in rows["track"]
    assert "up to date" in rows["lookup"] and "config config changed" in rows["report"]  # reads it all
    scripted.interrupt_track, scripted.calls = False, []
    code, _ = _cli("run", pipe)
    assert code == 0 and scripted.calls == ["track", "report"]
    assert read_stamp(track)["sections"]["controller"] != ""


def test_ctrl_c_in_any_stage_stops_the_run_with_130_and_caches_nothing(tmp_path, scripted):
    pipe = _write_pipeline(tmp_path)
    scripted.keyboard = {"lookup"}
    code, lines = _cli("run", pipe)
    assert code == 130 and len(lines) >= 1 and "lookup: interrupted" in lines[-1]
    assert scripted.calls[-1] == "lookup" and "track" not in scripted.calls
    assert read_stamp(tmp_path / "res" / "sweep.h5") is not None  # the stages before it are kept
    assert read_stamp(tmp_path / "res" / "lookup.h5") is None


def test_a_partial_sweep_is_not_cached_and_stops_the_run_with_1(tmp_path, scripted):
    pipe = _write_pipeline(tmp_path)
    scripted.partial_sweep = 3
    with pytest.raises(StageIncomplete, match="sweep did not complete"):
        run_mod.run_pipeline(pipe, echo=lambda s: None)
    code, _ = _cli("run", pipe)
    assert code == 1
    assert (tmp_path / "res" / "sweep.h5").exists() and read_stamp(tmp_path / "res" / "sweep.h5") is None
    assert "lookup" not in scripted.calls
    scripted.partial_sweep, scripted.calls = 0, []
    run_mod.run_pipeline(pipe, echo=lambda s: None)
    assert scripted.calls == ["sweep", "lookup", "track", "report"]


def test_interrupted_error_is_exit_130():
    assert Interrupted("x").exit_code == 130 and StageIncomplete("x").exit_code == 1


def test_a_new_version_reruns_every_stage_and_status_names_it(tmp_path, scripted, monkeypatch):
    pipe = _write_pipeline(tmp_path)
    run_mod.run_pipeline(pipe, echo=lambda s: None)
    stamp = read_stamp(tmp_path / "res" / "sweep.h5")
    assert stamp["versions"] == {"softnav": cache_mod.__version__, "schema": str(cache_mod.SCHEMA_VERSION)}
    monkeypatch.setitem(cache_mod.VERSIONS, "softnav", "99.0.0")
    _code, lines = _cli("run", pipe, "--status")
    rows = {ln.split()[0]: ln for ln in lines[:-1]}
    assert f"softnav version {cache_mod.__version__} -> 99.0.0" in rows["mesh"]
    assert all("would run" in rows[s] for s in ("mesh", "truth", "sweep"))
    scripted.calls = []
    run_mod.run_pipeline(pipe, echo=lambda s: None)
    assert scripted.calls == ["mesh", "truth", "sweep", "lookup", "track", "report"]


def test_status_names_the_changed_section_and_runs_nothing(tmp_path, scripted):
    pipe = _write_pipeline(tmp_path)
    run_mod.run_pipeline(pipe, echo=lambda s: None)
    code, lines = _cli("run", pipe, "--status")
    assert code == 0 and lines[-1].endswith("0 of 6 stages would or may run")
    pipe = _write_pipeline(tmp_path, lambda c: c.setdefault("cavity", {}).update(diameter_mm=250.0))
    scripted.calls = []
    code, lines = _cli("run", pipe, "--status")
    rows = {ln.split()[0]: ln for ln in lines[:-1]}
    assert scripted.calls == [] and code == 0
    assert "up to date" in rows["sweep"] and "config cavity changed" in rows["lookup"]
    assert "config cavity changed" in rows["track"]  # track reads the cavity itself, too
    (tmp_path / "res" / "sweep.h5").write_text("edited")
    _, lines = _cli("run", pipe, "--status")
    assert "output changed since it was stamped" in {ln.split()[0]: ln for ln in lines[:-1]}["sweep"]


def test_nominal_keys_the_rom_section_only_when_it_builds_a_reduced_model(ci_config):
    nominal = STAGES["nominal"]
    online = ci_config.model_copy(update={"controller": ci_config.controller.model_copy(update={"jacobian": "online"})})
    assert "rom" not in nominal.key_sections(ci_config) and "rom" in nominal.key_sections(online)
    rom2 = online.model_copy(update={"rom": online.rom.model_copy(update={"seed": online.rom.seed + 1})})
    assert nominal.key_sections(rom2)["rom"] != nominal.key_sections(online)["rom"]


# ----------------------------------------------------------------------------- overlays


def test_an_overlay_extends_its_config_and_reads_its_files_from_there(tmp_path):
    base = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "path.csv").write_text("x,y,z\n0,0,1\n1,0,1\n")
    base["trajectory"] = {"kind": "csv", "csv_file": "path.csv"}
    (tmp_path / "cfg" / "base.yaml").write_text(yaml.safe_dump(base))
    (tmp_path / "out").mkdir()
    over = tmp_path / "out" / "calibrated.yaml"
    over.write_text("overlay_of: base\nextends: ../cfg/base.yaml\nrobot:\n  material:\n    shear_modulus_mpa: 0.0437\n")
    cfg, ref = load_config(over), load_config(tmp_path / "cfg" / "base.yaml")
    assert cfg.robot.material.shear_modulus_mpa == 0.0437 and cfg.name == ref.name
    assert Path(cfg.trajectory.csv_file) == (tmp_path / "cfg" / "path.csv").resolve()
    assert cfg.controller == ref.controller and cfg.robot.geometry == ref.robot.geometry
    # the base as it is now, not as it was when the overlay was written
    base["controller"] = {**base.get("controller", {}), "gain": 0.63}
    (tmp_path / "cfg" / "base.yaml").write_text(yaml.safe_dump(base))
    assert load_config(over).controller.gain == 0.63


@pytest.mark.parametrize(
    "text, match",
    [
        ("overlay_of: ci\nrobot: {material: {shear_modulus_mpa: 0.04}}\n", "an overlay of config 'ci' with no extends"),
        ("extends: missing.yaml\n", "extends = 'missing.yaml': no such file"),
        ("extends: [a]\n", "expected the path of a config file"),
        ("extends: self.yaml\n", "more than 8 levels"),
    ],
)
def test_a_bad_overlay_is_one_line_exit_2(tmp_path, text, match):
    path = tmp_path / "self.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(path)
    code, lines = _cli("mesh", path, "-o", tmp_path / "m")
    assert code == 2 and len(lines) == 1 and str(path) in lines[0] and not (tmp_path / "m").exists()


def test_calibrated_overlay_holds_only_what_changed(ci_config):
    from softnav.config import config_overlay, overlay_config

    mat = ci_config.robot.material.model_copy(update={"shear_modulus_mpa": 0.05})
    new = ci_config.model_copy(update={"robot": ci_config.robot.model_copy(update={"material": mat})})
    overlay = config_overlay(ci_config, new)
    assert overlay == {"robot": {"material": {"shear_modulus_mpa": 0.05}}}
    assert overlay_config(ci_config, overlay) == Config_validate(new)
    with pytest.raises(ConfigError, match="shear_modulus_mpa"):
        overlay_config(ci_config, {"robot": {"material": {"shear_modulus_mpa": -1.0}}}, "fit.yaml")


def Config_validate(cfg):
    from softnav.config import Config

    return Config.model_validate(json.loads(cfg.model_dump_json()))


def test_a_results_folder_that_is_a_file_is_one_line_exit_2(tmp_path, scripted):
    pipe = _write_pipeline(tmp_path)
    (tmp_path / "taken").write_text("a file")
    code, lines = _cli("run", pipe, "--results", tmp_path / "taken")
    assert code == 2 and len(lines) == 1 and "taken" in lines[0] and "existing file" in lines[0]
    assert scripted.calls == [] and (tmp_path / "taken").read_text() == "a file"
