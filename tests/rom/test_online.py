"""The reduced model live (issue 12 items 3-4): the ``rom`` plant and the ``online`` Jacobian
on a tiny ci reduced model (3 x 3 sweep, a 3-level lattice: built in seconds), against
independent references: reduced solves from rest (the plant's warm-started sequence),
the analytic mode's camera projection of the same sensitivities, central finite
differences of reduced solves; and the config refusals and the pipeline's wiring."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from softnav.config import Config, load_config
from softnav.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
#: a short path through the interior of [0, u_max]^3 (all chambers pressurised on the way)
PATH_KPA = np.array([[0.0, 0.0, 0.0], [8.0, 2.0, 0.0], [16.0, 6.0, 3.0], [22.0, 14.0, 6.0], [15.0, 20.0, 9.0]])


def _tiny_raw() -> dict:
    raw = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    raw["sweep"] = {"points_per_axis": 3, "store_displacements": True}
    raw["rom"] = {"lattice_levels": [0.0, 0.5, 1.0], "validation_points": 0, "local_ecsw_tolerance": None}
    return raw


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(cfg, sweep.h5, rom.h5, LocalRom) of a tiny ci model."""
    from softnav.stages.base import RunContext
    from softnav.stages.rom import build_rom_file, load_rom
    from softnav.sweep.engine import run_sweep

    folder = tmp_path_factory.mktemp("tiny_rom")
    cfg = Config.model_validate(_tiny_raw())
    sweep = folder / "sweep.h5"
    run_sweep(cfg, sweep, workers=0)
    rom_path = folder / "rom.h5"
    build_rom_file(cfg, sweep, rom_path, RunContext())
    rom, _, _ = load_rom(cfg, rom_path)
    return cfg, sweep, rom_path, rom


def _cold(rom, solver, p):
    res = rom.newton(solver).solve(np.asarray(p, float), with_sensitivity=True)
    assert res.converged, res.message
    return res


@pytest.mark.slow  # the tiny model's sweep and reduced model (module fixture): ~5 s idle
def test_rom_plant_pose_is_the_reduced_solution_from_rest_along_a_warm_sequence(tiny):
    """The plant solves warm-started along the path; each pose equals an independent
    reduced solve from rest at the same pressures (the same equilibrium, to the Newton
    tolerance), and a reading within the tolerance is served without a solve."""
    from softnav.plant.robot import LinearPlant
    from softnav.plant.rom_plant import RomPlant

    cfg, _, _, rom = tiny
    plant = RomPlant(rom, cfg.solver, LinearPlant(), tolerance_kpa=0.05)
    for p in PATH_KPA:
        pos, axis = plant.tip_pose(p)
        ref = _cold(rom, cfg.solver, p).pose
        assert np.linalg.norm(pos - ref.position_mm) < 2e-3
        assert np.degrees(np.arccos(min(1.0, float(axis @ ref.axis)))) < 2e-3
    solves = plant.stats()["solves"]
    again, _ = plant.tip_pose(PATH_KPA[-1] + 0.02)  # within 0.05 kPa of the last solved state
    assert plant.stats()["solves"] == solves and plant.stats()["served_unsolved"] >= 1
    np.testing.assert_array_equal(again, pos)
    u = plant.displacement()
    assert u.shape == (rom.n // 3, 3) and np.all(np.isfinite(u))
    # the P-V relation is the one it was given
    np.testing.assert_allclose(plant.volume_from_pressure(PATH_KPA[2]), LinearPlant().volume_from_pressure(PATH_KPA[2]))


@pytest.mark.slow  # the tiny model's sweep and reduced model (module fixture)
def test_a_tip_load_moves_the_rom_plant_by_the_truth_sweeps_compliance(tiny):
    """plant.tip_load on the rom plant (softnav.plant.loads.loaded_plant): the reduced model
    keeps solving the free pose and the load moves it through the exact tip compliance of
    the truth sweep the plant was built on (its P-V plant's samples), as on the table plant;
    here checked at a sample of that sweep, where the compliance is the sample's own."""
    from softnav.io.schema import read_sweep
    from softnav.plant.fem_plant import FemPlant
    from softnav.plant.loads import LoadedPlant, loaded_plant
    from softnav.plant.rom_plant import RomPlant

    cfg, sweep, _, rom = tiny
    truth = FemPlant.from_file(sweep)
    s = read_sweep(sweep).samples
    m = int(np.flatnonzero((s["pressure_kpa"] == [27.5, 0.0, 0.0]).all(axis=1))[0])
    f = np.array([0.0, 0.02, 0.0])
    raw = _tiny_raw()
    raw["plant"] = dict(raw["plant"], model="rom", tip_load={"force_n": f.tolist(), "start_s": 0.0})
    free = RomPlant(rom, cfg.solver, truth, tolerance_kpa=0.0)
    loaded = loaded_plant(Config.model_validate(raw), RomPlant(rom, cfg.solver, truth, tolerance_kpa=0.0), lambda: 1.0)
    assert isinstance(loaded, LoadedPlant)
    x0, _ = free.tip_pose(s["pressure_kpa"][m])
    x, _ = loaded.tip_pose(s["pressure_kpa"][m])
    np.testing.assert_allclose(x - x0, s["dpos_df"][m] @ f, atol=1e-9)
    assert np.linalg.norm(x - x0) > 0.5  # 20 mN moves the ci tip ~1 mm
    assert loaded.stats()["solves"] >= 1  # the reduced model solved, the load on top


@pytest.mark.slow  # the solver process's start (imports, numba, the model): 20 s at load 6
def test_non_blocking_rom_plant_carries_to_first_order_then_serves_the_solve(tiny):
    """Real-time mode: ``tip_pose`` never waits; it returns the last solved pose carried by
    its sensitivities, and the solver process's result then gives the reduced equilibrium."""
    from softnav.plant.robot import LinearPlant
    from softnav.plant.rom_plant import RomPlant

    cfg, _, rom_path, rom = tiny
    with RomPlant.from_file(cfg, rom_path, LinearPlant(), tolerance_kpa=0.05, blocking=False) as plant:
        rest = _cold(rom, cfg.solver, np.zeros(3))
        p = np.array([1.0, 0.5, 0.0])
        t0 = time.perf_counter()
        first, _ = plant.tip_pose(p)
        served_in = time.perf_counter() - t0
        np.testing.assert_allclose(first, rest.pose.position_mm + rest.dpos_du @ p, atol=2e-3)
        deadline = time.monotonic() + 120.0  # until the first solve is in (20 s on the 8-node element)
        while plant.stats()["solves"] < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        pos, _ = plant.tip_pose(p)
        assert np.linalg.norm(pos - _cold(rom, cfg.solver, p).pose.position_mm) < 2e-3
        assert plant.stats()["carried"] >= 1
    # no waiting inside the call: the solver process was only starting (imports, numba, the
    # model: 10-20 s), so 1 s is far below a wait and far above a shared machine's stalls
    assert served_in < 1.0


@pytest.mark.slow  # the tiny model's sweep and reduced model (module fixture): ~5 s idle
def test_online_jacobian_is_the_projected_reduced_sensitivity_and_matches_finite_differences(tiny, tmp_path):
    """One control step in ``online`` mode: its Jacobian is analytic_jacobian (the analytic
    mode's camera projection) of the reduced model's sensitivities at the current pressures,
    and agrees with central differences of the pointing point's image under reduced solves."""
    from softnav.control.camera import project_points
    from softnav.control.controller import Controller, controller_params
    from softnav.control.jacobian import analytic_jacobian
    from softnav.control.online import OnlineRomSensitivities
    from softnav.geometry.cavity import cavity_from_config
    from softnav.geometry.frames import tip_frames
    from softnav.lookup.targets import load_table
    from softnav.stages import LOOKUP
    from softnav.stages.base import RunContext

    cfg, sweep, _, rom = tiny
    cfg = cfg.model_copy(update={"controller": cfg.controller.model_copy(update={"jacobian": "online"})})
    cavity = cavity_from_config(cfg.cavity)
    LOOKUP.run(cfg, {"sweep": sweep}, tmp_path / "lookup.h5", RunContext())
    online = OnlineRomSensitivities(rom, cfg.solver)
    ctrl = Controller(load_table(tmp_path / "lookup.h5", cavity), cavity, controller_params(cfg), online)
    u = np.array([20.0, 12.0, 4.0])
    ref = _cold(rom, cfg.solver, u)
    pos, axis = ref.pose.position_mm, ref.pose.axis
    hit = cavity.intersect(pos, axis)
    step = ctrl.step(u, pos, axis, hit.points[0] + 1.0)
    assert step.n_neighbours == 0 and online.stats()["solves"] == 1
    rot = tip_frames(axis[None])[0][0]
    expected = analytic_jacobian(ref.dpos_du, ref.daxis_du, pos, rot[:, 2], hit.points[0], rot, hit.normal[0])
    np.testing.assert_allclose(step.jacobian, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())
    h, fd = 0.05, np.zeros((2, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        img = []
        for sign in (1.0, -1.0):
            pose = _cold(rom, cfg.solver, u + sign * e).pose
            s = cavity.intersect(pose.position_mm, pose.axis).points[0]
            img.append(project_points(s[None], pos, rot)[0][0])
        fd[:, k] = (img[0] - img[1]) / (2 * h)
    np.testing.assert_allclose(step.jacobian, fd, rtol=0, atol=2e-2 * np.abs(fd).max())


@pytest.mark.slow  # the solver process's start (imports, numba, the model): ~10 s
def test_budgeted_online_jacobian_serves_the_solve_at_its_own_pressures_or_the_newest_older_one(tiny):
    """The real-time online Jacobian: with a budget the solve fits in, every step gets the
    reduced sensitivities at its own pressures: those of the same warm sequence solved
    here (to round-off), and those of independent solves from rest to 2e-3 of the largest
    entry. The latter differ by the Newton tolerance's effect on the last iterate's
    tangent: 1e-4 held on the 8-node element; on the 20-node one measured 4.4e-4 here and
    up to 1.8e-4 on the 5-level lattice of test_local, where the two states differ by
    1e-8 mm, and 1e-9 with the solver tolerances tightened to 1e-9 mm / 1e-12 (so the
    cause is the stopping point, not the model). With a zero budget the step never waits,
    gets the newest older result, and the stats count those steps as stale with their lag
    in kPa."""
    from softnav.control.online import BudgetedRomSensitivities

    cfg, _, rom_path, rom = tiny
    cfg_json = Config.model_validate(cfg.model_dump()).model_dump_json()
    # a budget every solve fits in: 5 s on the 8-node element; on the 20-node one a cold
    # solve in a new box took > 5 s on the shared machine (load 12), hence 60 s (the step
    # returns as soon as its solve is in, so the budget costs nothing when it is fast)
    with BudgetedRomSensitivities(cfg_json, str(rom_path), budget_s=60.0) as online:
        warm = rom.newton(cfg.solver)  # the solver process's sequence: rest, then each step
        assert warm.solve(np.zeros(3)).converged
        for p in PATH_KPA[1:]:
            dpos, daxis = online(p)
            same = warm.solve(p, with_sensitivity=True)
            np.testing.assert_allclose(dpos, same.dpos_du, rtol=0, atol=1e-8 * np.abs(same.dpos_du).max())
            np.testing.assert_allclose(daxis, same.daxis_du, rtol=0, atol=1e-8 * np.abs(same.daxis_du).max())
            ref = _cold(rom, cfg.solver, p)
            np.testing.assert_allclose(dpos, ref.dpos_du, rtol=0, atol=2e-3 * np.abs(ref.dpos_du).max())
            np.testing.assert_allclose(daxis, ref.daxis_du, rtol=0, atol=2e-3 * np.abs(ref.daxis_du).max())
        st = online.stats()
        assert st["fresh_fraction"] == 1.0 and st["solves"] == 4 and st["failures"] == 0
    with BudgetedRomSensitivities(cfg_json, str(rom_path), budget_s=0.0) as online:
        t0 = time.perf_counter()
        assert online(PATH_KPA[1]) is None  # nothing solved yet, and no waiting for it
        waited = time.perf_counter() - t0
        deadline = time.monotonic() + 120.0  # until the first solve is in (20 s on the 8-node element)
        while online.stats()["solves"] < 1 and time.monotonic() < deadline:
            online._collect(0.05)
        dpos, _ = online(PATH_KPA[2])  # the solve at PATH_KPA[1], handed to a step at PATH_KPA[2]
        np.testing.assert_allclose(dpos, _cold(rom, cfg.solver, PATH_KPA[1]).dpos_du, atol=1e-4 * np.abs(dpos).max())
        st = online.stats()
        assert st["fresh_fraction"] == 0.0 and st["process_lost_at_step"] == -1
        np.testing.assert_allclose(st["stale_lag_max_kpa"], np.linalg.norm(PATH_KPA[2] - PATH_KPA[1]))
        # the solver process dies: the step falls back to the table (None), the run goes on
        online._proc.kill()
        online._proc.join(5.0)
        assert online(PATH_KPA[3]) is None and online(PATH_KPA[4]) is None
        assert online.stats()["process_lost_at_step"] == 3
    assert waited < 1.0  # the process was starting (~10 s): no wait for it (as in the test above)


def test_online_budget_must_stay_below_one_control_period():
    raw = _tiny_raw()
    raw["controller"] = dict(raw.get("controller") or {}, jacobian="online", online_budget_s=0.06)
    with pytest.raises(ValueError, match="online_budget_s"):
        Config.model_validate(raw)


def test_online_modes_refuse_a_sweep_without_displacements(tmp_path):
    raw = _tiny_raw()
    raw["sweep"]["store_displacements"] = False
    for section, key, value in (("controller", "jacobian", "online"), ("plant", "model", "rom")):
        bad = dict(raw, **{section: dict(raw.get(section, {}), **{key: value})})
        path = tmp_path / f"{key}.yaml"
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError) as err:
            load_config(path)
        msg = str(err.value)
        assert "\n" not in msg and f"{section}.{key}" in msg and "sweep.store_displacements" in msg


def test_pipeline_runs_the_reduced_models_only_when_needed(ci_config):
    """track reads rom (online) and truth_rom (rom plant) only in those modes; the runner
    adds the implicit stages from ``inputs_for(cfg)``; a default config keeps its plant hash."""
    from softnav.hashing import section_hashes
    from softnav.pipeline.runner import _with_implicit
    from softnav.stages import STAGES, TRACK

    assert TRACK.inputs_for(ci_config) == ("lookup", "truth")
    assert _with_implicit(["sweep", "lookup", "track"], STAGES, ci_config) == ["truth", "sweep", "lookup", "track"]
    live = ci_config.model_copy(
        update={
            "controller": ci_config.controller.model_copy(update={"jacobian": "online"}),
            "plant": ci_config.plant.model_copy(update={"model": "rom"}),
        }
    )
    assert set(TRACK.inputs_for(live)) == {"lookup", "truth", "truth_rom", "rom"}
    assert STAGES["probe"].inputs_for(live) == ("truth", "truth_rom")
    assert _with_implicit(["sweep", "lookup", "track"], STAGES, live) == [
        "truth", "truth_rom", "sweep", "rom", "lookup", "track",
    ]  # fmt: skip
    default = Config.model_validate(ci_config.model_dump(mode="json"))
    assert "model" not in default.plant.model_dump() and section_hashes(default, ("plant",)) == section_hashes(
        ci_config, ("plant",)
    )


def test_rom_without_symmetry_copies_uses_no_rotations(ci_config):
    """The fabricated plant's truth config (sweep.symmetry_copies false) gets no rotation
    copies in its reduced model, whatever the mesh; the nominal ci mesh gets them."""
    from softnav.mesh.build import build_mesh
    from softnav.plant.deviations import truth_config
    from softnav.rom.build import rotation_copies

    points = build_mesh(ci_config.robot).points
    assert rotation_copies(ci_config, points) is not None
    fab = load_config(ROOT / "configs" / "ci_fabricated.yaml")
    tcfg = truth_config(fab)
    assert not tcfg.sweep.symmetry_copies
    assert rotation_copies(tcfg, points) is None


@pytest.mark.slow  # six stages (two sweeps, two reduced models, lookup, track) end to end
def test_fake_clock_track_with_the_rom_plant_and_the_online_jacobian(tmp_path):
    """softnav run's stages on the tiny model with both live models (fake clock, 40 steps):
    the implicit rom and truth_rom stages run, track.h5 records the plant's true pose
    from its reduced model and both models' solve statistics."""
    from softnav.io import schema
    from softnav.pipeline.runner import RunOptions, run_stages

    raw = _tiny_raw()
    raw["controller"] = dict(raw["controller"], jacobian="online")
    raw["plant"] = dict(raw["plant"], model="rom")
    raw["track"] = dict(raw["track"], realtime=False, max_steps=40)
    cfg = Config.model_validate(raw)
    done = run_stages(cfg, ["sweep", "lookup", "track"], tmp_path, options=RunOptions(workers=0))
    assert list(done) == ["truth", "truth_rom", "sweep", "rom", "lookup", "track"]
    data = schema.read_track(done["track"].output)
    a = data.attrs
    assert a["status"] == "completed" and a["online_solves"] == 40 and a["online_failures"] == 0
    assert a["plant_rom_blocking"] and a["plant_rom_solves"] > 0 and a["plant_rom_failures"] == 0
    assert a["rom_sha256"] and a["truth_rom_sha256"]
    assert np.all(np.isfinite(data.steps["true_error_mm"]))


@pytest.mark.slow  # three stages (a sweep, its reduced model, probe) end to end
def test_fake_clock_probe_runs_against_the_rom_plant(tmp_path):
    """probe reads truth_rom with plant.model: rom (its inputs_for), so the calibration run
    meets the same simulated robot as track."""
    from softnav.io import schema
    from softnav.pipeline.runner import RunOptions, run_stages

    raw = _tiny_raw()
    raw["plant"] = dict(raw["plant"], model="rom")
    raw["probe"] = {"points": 4, "realtime": False}
    done = run_stages(Config.model_validate(raw), ["probe"], tmp_path, options=RunOptions(workers=0))
    assert list(done) == ["truth", "truth_rom", "probe"]
    data = schema.read_probe(done["probe"].output)
    assert data.attrs["status"] == "completed" and np.all(np.isfinite(data.points["index"]))
