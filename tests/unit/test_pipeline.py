"""Pipeline caching with fake fast stages (no FEM), study overrides, and bad input via the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from softnav.cli import app
from softnav.config import load_config
from softnav.errors import ConfigError, SoftnavError
from softnav.hashing import content_hash as section_hash
from softnav.pipeline import runner as run_mod
from softnav.pipeline.model import load_study, make_variant, study_variants
from softnav.stages import STAGES
from softnav.stages.base import RunContext, Summary
from softnav.stages.cache import read_stamp

ROOT = Path(__file__).resolve().parents[2]


def fake_stage(real, func):
    """A stage with ``real``'s declarations (sections, inputs, output, key) and ``func`` as its run."""

    def run(self, cfg, inputs, output, ctx: RunContext):
        func(cfg, inputs, Path(output), ctx)
        return Summary(output=Path(output))

    return type(f"Fake{type(real).__name__}", (type(real),), {"run": run})()


class FakeStages:
    """Registry with the real keys and dependencies, and stage functions that write a small
    file derived from what the real stage reads (so content hashes behave like the real ones)."""

    def __init__(self):
        self.calls: list[str] = []
        self.fail: set[str] = set()

    def _func(self, name):
        def func(cfg, inputs, output: Path, ctx: RunContext):
            self.calls.append(name)
            if name in self.fail:
                raise SoftnavError(f"{name} failed on purpose")
            body = (
                STAGES[name].key_sections(cfg)
                if name in ("sweep", "truth")
                else {
                    "cfg": section_hash(cfg),
                    "inputs": {k: Path(v).read_bytes().hex()[:16] for k, v in inputs.items() if Path(v).is_file()},
                }
            )
            if name in ("mesh", "report"):
                output.mkdir(parents=True, exist_ok=True)
                (output / "a.json").write_text(json.dumps(body))
                (output / "stats.json").write_text(json.dumps({"error_rms_mm": cfg.controller.gain}))
            elif name == "track":
                _fake_track(output, cfg.controller.gain)
            else:
                output.write_text(json.dumps(body))

        return func

    def registry(self):
        return {k: fake_stage(v, self._func(k)) for k, v in STAGES.items()}


def _fake_track(path: Path, gain: float) -> None:
    import numpy as np

    from softnav.io.schema import TrackData, write_track

    steps = {"time_s": np.arange(4.0), "error_mm": np.full(4, 10 * gain)}
    write_track(path, TrackData.blank(4, 3, steps, link="fake", rate_hz=1.0))


#: importable by spawned worker processes as "test_pipeline:SPAWN_REGISTRY"
SPAWN_REGISTRY = FakeStages().registry()


def _write_pipeline(tmp_path: Path, edit=None, stages=None) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    if edit:
        edit(cfg)
    (tmp_path / "configs").mkdir(exist_ok=True)
    (tmp_path / "configs" / "c.yaml").write_text(yaml.safe_dump(cfg))
    (tmp_path / "pipelines").mkdir(exist_ok=True)
    pipe = tmp_path / "pipelines" / "p.yaml"
    pipe.write_text(
        yaml.safe_dump(
            {
                "name": "t",
                "config": "../configs/c.yaml",
                "results": str(tmp_path / "res"),
                "stages": stages or ["mesh", "sweep", "lookup", "track", "report"],
            }
        )
    )
    return pipe


def _run(pipe, fake, **kw):
    lines = []
    done = run_mod.run_pipeline(pipe, registry=fake.registry(), echo=lines.append, **kw)
    return {k: v.status for k, v in done.items()}, lines


def test_second_run_skips_and_force_reruns(tmp_path):
    fake = FakeStages()
    pipe = _write_pipeline(tmp_path)
    status, _ = _run(pipe, fake)
    assert status == dict.fromkeys(["mesh", "truth", "sweep", "lookup", "track", "report"], "ran")
    stamp = read_stamp(tmp_path / "res" / "sweep.h5")
    assert set(stamp["sections"]) == {"robot", "solver", "sweep"} and stamp["output_sha256"]
    assert set(read_stamp(tmp_path / "res" / "track.h5")["inputs"]) == {"lookup", "truth"}
    fake.calls.clear()
    status, lines = _run(pipe, fake)
    assert fake.calls == [] and set(status.values()) == {"skipped"}
    assert "sweep: up to date (skipped)" in lines
    status, _ = _run(pipe, fake, force=True)
    assert set(status.values()) == {"ran"} and len(fake.calls) == 6


def test_changed_material_reruns_from_the_sweep_on(tmp_path):
    fake = FakeStages()
    _run(_write_pipeline(tmp_path), fake)
    fake.calls.clear()

    def stiffer(c):
        c["robot"]["material"]["shear_modulus_mpa"] = 0.05

    status, _ = _run(_write_pipeline(tmp_path, stiffer), fake)
    assert status["mesh"] == "skipped"
    assert fake.calls == ["truth", "sweep", "lookup", "track", "report"]  # the old plant is the model x 1.1


def test_changed_controller_reruns_track_and_report_only(tmp_path):
    fake = FakeStages()
    _run(_write_pipeline(tmp_path), fake)
    fake.calls.clear()
    _run(_write_pipeline(tmp_path, lambda c: c.setdefault("controller", {}).update(gain=0.3)), fake)
    assert fake.calls == ["track", "report"]


def test_tampered_output_reruns_and_failed_run_keeps_old_result_unstamped(tmp_path):
    fake = FakeStages()
    pipe = _write_pipeline(tmp_path)
    _run(pipe, fake)
    lookup = tmp_path / "res" / "lookup.h5"
    lookup.write_text("edited by hand")
    fake.calls.clear()
    _run(pipe, fake)
    assert fake.calls == ["lookup"]  # rewritten identically: downstream keys unchanged, skipped
    before, stamp = lookup.read_bytes(), read_stamp(lookup)
    fake.fail = {"lookup"}
    pipe2 = _write_pipeline(tmp_path, lambda c: c.setdefault("cavity", {}).update(diameter_mm=250.0))
    with pytest.raises(SoftnavError, match="on purpose"):
        _run(pipe2, fake)
    # the old output is kept, but its stamp went before the stage started: it is never
    # taken for the new key, nor for the old one
    assert lookup.read_bytes() == before and stamp is not None and read_stamp(lookup) is None
    fake.fail, fake.calls = set(), []
    _run(_write_pipeline(tmp_path), fake)  # the old config back: the old key, but no stamp
    assert fake.calls == ["lookup"]


def test_stage_subset_needs_existing_upstream(tmp_path):
    fake = FakeStages()
    with pytest.raises(SoftnavError, match=r"needs .*sweep\.h5"):
        _run(_write_pipeline(tmp_path, stages=["lookup"]), fake)
    _run(_write_pipeline(tmp_path, stages=["sweep"]), fake)
    fake.calls.clear()
    status, _ = _run(_write_pipeline(tmp_path, stages=["lookup"]), fake)
    assert fake.calls == ["lookup"] and list(status) == ["lookup"]


# ----------------------------------------------------------------------------- studies


@pytest.fixture(autouse=True)
def _few_study_stats(monkeypatch):
    """Two statistics instead of six: the study plot is the slow part of these tests."""
    from softnav.pipeline import study as study_mod

    monkeypatch.setattr(study_mod, "TABLE_STATS", ("error_mean_mm", "within_10mm_fraction"))


def _write_study(tmp_path: Path, vary: dict, **extra) -> Path:
    shutil.copy(ROOT / "configs" / "ci.yaml", tmp_path / "base.yaml")
    doc = {
        "name": "s",
        "base": "base.yaml",
        "vary": vary,
        "stages": ["sweep", "lookup", "track"],
        "results": str(tmp_path / "study"),
        "cache": str(tmp_path / "cache"),
        **extra,
    }
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_study_variants_share_the_cache(tmp_path):
    from softnav.pipeline import study as study_mod

    fake = FakeStages()
    path = _write_study(tmp_path, {"sweep.points_per_axis": [3, 4], "controller.jacobian": ["fitted", "analytic"]})
    rows, out = study_mod.run_study(path, registry=fake.registry(), echo=lambda s: None)
    assert [r["sweep.points_per_axis"] for r in rows] == [3, 3, 4, 4]
    assert fake.calls.count("sweep") == 2 and fake.calls.count("track") == 4
    assert fake.calls.count("truth") == 2  # plant grid follows sweep.points_per_axis unless fixed
    assert (out / rows[0]["variant"] / "sweep.h5").is_symlink()
    gain = load_config(tmp_path / "base.yaml").controller.gain  # the fake track's error is 10 * gain
    assert rows[0]["error_mean_mm"] == pytest.approx(10 * gain)
    assert rows[0]["within_10mm_fraction"] == (1.0 if 10 * gain <= 10 else 0.0)
    assert len(list((tmp_path / "cache" / "sweep").iterdir())) == 2
    csv = (out / "study.csv").read_text().splitlines()
    assert csv[0].startswith("variant,sweep.points_per_axis,controller.jacobian,status") and len(csv) == 5
    assert "| 000_points_per_axis-3_jacobian-fitted |" in (out / "study.md").read_text()
    assert (out / "study.png").read_bytes().startswith(b"\x89PNG")
    fake.calls.clear()
    study_mod.run_study(path, registry=fake.registry(), echo=lambda s: None)
    assert fake.calls == []
    study_mod.run_study(path, registry=fake.registry(), echo=lambda s: None, force=True)
    assert fake.calls.count("sweep") == 2 and fake.calls.count("track") == 4  # shared entries rebuilt once


def test_study_on_spawned_processes(tmp_path):
    from softnav.pipeline import study as study_mod

    path = _write_study(tmp_path, {"controller.gain": [0.2, 0.4]})
    rows, _out = study_mod.run_study(path, workers=2, registry=f"{__name__}:SPAWN_REGISTRY", echo=lambda s: None)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert [r["error_mean_mm"] for r in rows] == pytest.approx([2.0, 4.0])
    for stage, n in (("sweep", 1), ("lookup", 1), ("truth", 1), ("track", 2)):
        assert len(list((tmp_path / "cache" / stage).iterdir())) == n


def test_check_against_reference(tmp_path):
    fake = FakeStages()
    pipe = _write_pipeline(tmp_path, lambda c: c.setdefault("controller", {}).update(gain=0.5))
    done = run_mod.run_pipeline(pipe, registry=fake.registry(), echo=lambda s: None)
    assert run_mod.check_against(done, {"error_rms_mm": 0.5}) == []  # the fake report's rms is the gain
    bad = run_mod.check_against(done, {"error_rms_mm": 2.0})
    assert len(bad) == 1 and bad[0].startswith("error_rms_mm = 0.5, reference 2")
    with pytest.raises(SoftnavError, match="not a JSON"):
        (tmp_path / "r.json").write_text("{")
        run_mod.read_reference(tmp_path / "r.json")


@pytest.mark.parametrize(
    "vary, match",
    [
        ({"sweep.points_per_axs": [3]}, r"vary\.sweep\.points_per_axs = 3: Extra inputs"),
        ({"sweep.points_per_axis": [1]}, r"vary\.sweep\.points_per_axis = 1: .*greater than or equal to 2"),
        ({"controller.jacobian": ["exact"]}, r"vary\.controller\.jacobian = 'exact'"),
        ({"name.x": [1]}, r"'name' is a value"),
    ],
)
def test_study_override_validation(tmp_path, vary, match):
    path = _write_study(tmp_path, vary)
    study, base, _ = load_study(path)
    with pytest.raises(ConfigError, match=match):
        study_variants(study, base, path)


def test_study_list_mode_and_fixed(tmp_path):
    path = _write_study(
        tmp_path, {"controller.gain": [0.2, 0.4], "plant.seed": [1, 2]}, mode="list", fixed={"plant.points_per_axis": 9}
    )
    study, base, _ = load_study(path)
    v = study_variants(study, base, path)
    assert [(c.controller.gain, c.plant.seed, c.plant.points_per_axis) for _, _, c in v] == [(0.2, 1, 9), (0.4, 2, 9)]
    bad = _write_study(tmp_path, {"controller.gain": [0.2, 0.4], "plant.seed": [1]}, mode="list")
    with pytest.raises(ConfigError, match="equal length"):
        load_study(bad)
    with pytest.raises(ConfigError, match=r"fixed\.plant\.seeds"):
        make_variant(
            {"name": "x", **yaml.safe_load((ROOT / "configs/ci.yaml").read_text())}, {}, "x", path, {"plant.seeds": 1}
        )


# ----------------------------------------------------------------------------- CLI


def _cli(*args):
    res = CliRunner().invoke(app, list(map(str, args)))
    return res.exit_code, res.output.strip().splitlines()


@pytest.mark.parametrize(
    "doc, match",
    [
        ("name: t\nconfig: ../configs/c.yaml\nstages: [mesh, swep]\n", "stages.1 = 'swep'"),
        ("name: t\nconfig: ../configs/missing.yaml\n", "config = '../configs/missing.yaml': no such file"),
        ("name: t\nconfig: [unclosed\n", "malformed YAML"),
        ("name: t\nname: u\nconfig: ../configs/c.yaml\n", "duplicate key 'name'"),
        ("name: t\nconfig: ../configs/c.yaml\nworkrs: 2\n", "workrs"),
        ("name: t\nconfig: ../configs/c.yaml\nstages: [sweep, sweep]\n", "listed twice"),
    ],
)
def test_run_bad_input_exits_2_with_one_line(tmp_path, doc, match):
    _write_pipeline(tmp_path)
    bad = tmp_path / "pipelines" / "bad.yaml"
    bad.write_text(doc)
    code, lines = _cli("run", bad)
    assert code == 2 and len(lines) == 1
    assert str(bad) in lines[0] and match in lines[0]


def test_run_bad_config_names_the_config_file(tmp_path):
    pipe = _write_pipeline(tmp_path, lambda c: c["robot"]["material"].update(shear_modulus_mpa=-1))
    code, lines = _cli("run", pipe)
    assert code == 2 and len(lines) == 1 and "c.yaml" in lines[0] and "shear_modulus_mpa" in lines[0]


def test_study_bad_key_exits_2(tmp_path):
    code, lines = _cli("study", _write_study(tmp_path, {"controller.gian": [0.1]}))
    assert code == 2 and len(lines) == 1 and "vary.controller.gian" in lines[0]


def test_shipped_pipelines_and_studies_load():
    from softnav.pipeline.model import load_pipeline

    for name in ("ci", "paper"):
        _p, cfg, res = load_pipeline(ROOT / "pipelines" / f"{name}.yaml")
        assert cfg.is_file() and res == Path("results") / name
    for f in (ROOT / "configs" / "studies").glob("*.yaml"):
        study, base, _ = load_study(f)
        assert len(study_variants(study, base, f)) >= 2


def test_cache_lock_excludes_and_takes_over_dead_holders(tmp_path):
    import os
    import socket
    import threading

    from softnav.pipeline.runner import cache_lock

    order, waits = [], []

    def second():
        with cache_lock(tmp_path, poll_s=0.01, on_wait=waits.append):
            order.append("second")

    with cache_lock(tmp_path, poll_s=0.01):
        t = threading.Thread(target=second)
        t.start()
        t.join(0.2)
        order.append("first")
    t.join(5)
    assert order == ["first", "second"] and len(waits) == 1 and not (tmp_path / ".lock").exists()
    # a lock left by a process that no longer exists on this host is taken over
    (tmp_path / ".lock").write_text(f"{socket.gethostname()} {2**22 + os.getpid()}")
    with cache_lock(tmp_path, poll_s=0.01):
        pass


def test_study_failed_variant_is_reported_and_exits_1(tmp_path, monkeypatch):
    from softnav.pipeline import study as study_mod

    fake = FakeStages()
    reg = fake.registry()

    def track(cfg, inputs, output, ctx):
        if cfg.controller.gain > 0.3:
            raise RuntimeError("diverged")
        _fake_track(output, cfg.controller.gain)

    reg["track"] = fake_stage(STAGES["track"], track)
    path = _write_study(tmp_path, {"controller.gain": [0.2, 0.4]})
    rows, _ = study_mod.run_study(path, registry=reg, echo=lambda s: None)
    assert rows[0]["status"] == "ok" and rows[1]["status"] == "failed: RuntimeError: diverged"
    assert rows[1]["error_mean_mm"] is None
    monkeypatch.setattr(study_mod, "run_study", lambda *a, **k: (rows, tmp_path))
    code, lines = _cli("study", path)
    assert code == 1 and "1 of 2 variants ok" in lines[-1]


def test_a_config_output_stage_feeds_the_later_stages(tmp_path):
    """A stage with ``config_output`` (calibrate: calibrated.yaml) writes an overlay; the
    stages after it run with the pipeline's config overlaid with it: a new fit reaches them,
    and so does a change to a section the overlay does not hold."""
    from softnav.stages.base import Stage

    seen: list[tuple[float, float]] = []

    class Fit(Stage):
        name, output, sections = "fit", "fit", ("robot",)
        config_output = "fitted.yaml"

        def run(self, cfg, inputs, output, ctx):
            output = Path(output)
            output.mkdir(parents=True, exist_ok=True)
            overlay = {"robot": {"material": {"shear_modulus_mpa": TARGET[0]}}}
            (output / "fitted.yaml").write_text(yaml.safe_dump(overlay))
            return Summary(output=output)

    class Use(Stage):
        name, output, sections, inputs = "use", "use.json", ("robot", "controller"), ("fit",)

        def run(self, cfg, inputs, output, ctx):
            seen.append((cfg.robot.material.shear_modulus_mpa, cfg.controller.gain))
            Path(output).write_text(json.dumps(seen[-1]))
            return Summary(output=Path(output))

    TARGET = [0.041]
    registry = {"fit": Fit(), "use": Use()}
    cfg, res = load_config(ROOT / "configs" / "ci.yaml"), tmp_path / "res"
    gain = cfg.controller.gain
    echo: list[str] = []
    run_mod.run_stages(cfg, ["fit", "use"], res, registry, echo=echo.append)
    assert seen == [(0.041, gain)] and any("the later stages use" in line for line in echo)
    run_mod.run_stages(cfg, ["fit", "use"], res, registry, echo=echo.append)
    assert len(seen) == 1  # cached: same calibration, same key
    TARGET[0] = 0.043
    run_mod.run_stages(cfg, ["fit", "use"], res, registry, run_mod.RunOptions(force=True), echo=echo.append)
    assert seen[-1] == (0.043, gain)
    # a section the fit does not touch, changed in the pipeline's config: "use" re-runs
    # with it (the stale-copy bug: calibrated.yaml used to be a whole copy of the config)
    other = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"gain": 0.63})})
    status = run_mod.pipeline_status(other, ["fit", "use"], res, registry)
    assert status[0] == ("fit", "up to date", "stamp matches")
    assert status[1][:2] == ("use", "would run") and "config controller changed" in status[1][2]
    run_mod.run_stages(other, ["fit", "use"], res, registry, echo=echo.append)
    assert seen[-1] == (0.043, 0.63) and len(seen) == 3
