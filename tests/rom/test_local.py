"""The local reduced model (softnav.rom.local) on the ci robot at its
production settings (element, K/mu, fibres, gravity of configs/ci.yaml), against the full
FEM: at its lattice states, between them at random pressures, along a warm path that
crosses cells, and its sensitivities against finite differences of its own solves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
LEVELS = [0.0, 0.1, 0.3, 0.6, 1.0]


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """(cfg, rom.h5 path, LocalRom, full Model) of the ci robot on a 5-level lattice."""
    from softnav.config import Config
    from softnav.stages.base import RunContext
    from softnav.stages.rom import build_rom_file, load_rom
    from softnav.sweep.engine import run_sweep

    folder = tmp_path_factory.mktemp("local_rom")
    raw = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    raw["sweep"] = {"points_per_axis": 3, "store_displacements": True}
    raw["rom"] = {"lattice_levels": LEVELS, "validation_points": 0, "local_ecsw_tolerance": None}
    cfg = Config.model_validate(raw)
    (folder / "local.yaml").write_text(yaml.safe_dump(raw))
    sweep = folder / "sweep.h5"
    run_sweep(cfg, sweep, workers=0)
    path = folder / "rom.h5"
    summary = build_rom_file(cfg, sweep, path, RunContext())
    assert summary.lattice_nodes == 45  # 5^3 nodes, one per rotation orbit: (125 - 5) / 3 + 5
    rom, model, _ = load_rom(cfg, path)
    return cfg, path, rom, model


def _full(cfg, p):
    from softnav.fem.model import Model
    from softnav.fem.solve import solve_from_rest
    from softnav.mesh.build import build_mesh

    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    res = solve_from_rest(model, p)
    assert res.converged
    return res.pose


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_local_model_is_exact_at_its_lattice_states(local):
    from softnav.rom.local import LocalRom

    cfg, _, rom, _ = local
    assert isinstance(rom, LocalRom)
    for frac in ([0.3, 0.0, 1.0], [0.6, 0.6, 0.1]):
        p = cfg.robot.u_max_kpa * np.array(frac)
        res = rom.newton(cfg.solver).solve(p)
        ref = _full(cfg, p)
        assert res.converged
        assert np.linalg.norm(res.pose.position_mm - ref.position_mm) < 1e-3


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_local_model_matches_the_full_fem_between_lattice_states(local):
    """Random pressures (not lattice nodes) against full solves from rest. The bound is
    about 3x the one measured on this 5-level lattice (max 0.018 mm, 0.024 deg over these
    points with the 8-node Q1/P0 cells and hoop rings; 0.017 mm, 0.025 deg with the 20-node
    P1 cells and the wrap's fibre points; the paper robot's 9-level default: 0.17 mm at 20
    points, docs/rom.md); a broken basis, offset or state transfer is millimetres off (the
    3-level lattice: 0.6 mm, 8-node element)."""
    cfg, _, rom, _ = local
    rng = np.random.default_rng(3)
    newton = rom.newton(cfg.solver)
    errs, axes = [], []
    for p in rng.uniform(0.0, cfg.robot.u_max_kpa, size=(4, 3)):
        res = newton.solve(p)  # warm from the previous point: a state transfer across cells
        ref = _full(cfg, p)
        assert res.converged
        errs.append(np.linalg.norm(res.pose.position_mm - ref.position_mm))
        axes.append(np.degrees(np.arccos(min(1.0, float(res.pose.axis @ ref.axis)))))
    assert max(errs) < 0.05, errs
    assert max(axes) < 0.05, axes


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_warm_path_across_cells_gives_the_cold_solution(local):
    """The Galerkin solution in a cell does not depend on where the Newton started: a warm
    path crossing cell boundaries ends where a solve from the cell's corner state does."""
    cfg, _, rom, _ = local
    warm = rom.newton(cfg.solver)
    um = cfg.robot.u_max_kpa
    path = np.linspace([0.02 * um, 0.5 * um, 0.2 * um], [0.7 * um, 0.15 * um, 0.45 * um], 9)
    keys = set()
    for p in path:
        res = warm.solve(p)
        assert res.converged
        keys.add(rom.cell(p)[0])
    assert len(keys) >= 3  # it did cross cells
    cold = rom.newton(cfg.solver).solve(path[-1])
    assert np.linalg.norm(res.pose.position_mm - cold.pose.position_mm) < 1e-5
    np.testing.assert_allclose(res.q, cold.q, atol=1e-6)


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_local_sensitivities_match_finite_differences_of_its_solves(local):
    cfg, _, rom, _ = local
    p = np.array([21.0, 8.0, 40.0])
    res = rom.newton(cfg.solver).solve(p, with_sensitivity=True)
    h = 0.05  # kPa, inside the cell (lattice levels 0, 5.5, 16.5, 33, 55 kPa)
    for k in range(3):
        dp = np.zeros(3)
        dp[k] = h
        assert rom.cell(p + dp)[0] == rom.cell(p - dp)[0] == rom.cell(p)[0]
        plus = rom.newton(cfg.solver).solve(p + dp).pose.position_mm
        minus = rom.newton(cfg.solver).solve(p - dp).pose.position_mm
        fd = (plus - minus) / (2 * h)
        np.testing.assert_allclose(res.dpos_du[:, k], fd, rtol=2e-3, atol=1e-4)


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_cli_solve_with_a_local_rom_gives_the_full_solve_keys(local):
    import json

    from typer.testing import CliRunner

    from softnav.cli import app

    cfg, path, _, _ = local
    yml = path.parent / "local.yaml"
    res = CliRunner().invoke(app, ["solve", str(yml), "-p", "12,40,3", "--rom", str(path), "--json", "--full-residual"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert got["model"] == "rom" and got["converged"]
    ref = _full(cfg, np.array([12.0, 40.0, 3.0]))
    assert np.linalg.norm(np.subtract(got["tip_position_mm"], ref.position_mm)) < 0.05
    assert len(got["dpos_du_mm_per_kpa"]) == 3 and got["full_residual"] > 0


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_local_rom_file_is_refused_for_another_lattice(local, tmp_path):
    from softnav.config import Config
    from softnav.errors import InputError
    from softnav.stages.rom import load_rom

    cfg, path, _, _ = local
    other = Config.model_validate(
        cfg.model_dump() | {"rom": cfg.rom.model_copy(update={"lattice_levels": [0.0, 0.5, 1.0]}).model_dump()}
    )
    with pytest.raises(InputError, match="a reduced model of another config"):
        load_rom(other, path)


@pytest.mark.parametrize("levels", [[0.1, 1.0], [0.0, 0.5, 0.4, 1.0], [0.0, 0.9], [0.0]])
def test_bad_lattice_levels_name_the_key(levels):
    from softnav.config import Config
    from softnav.errors import ConfigError

    raw = yaml.safe_load((ROOT / "configs" / "ci.yaml").read_text())
    raw["rom"] = {"lattice_levels": levels}
    with pytest.raises((ConfigError, ValueError), match="lattice_levels"):
        Config.model_validate(raw)


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_lattice_is_the_same_on_one_and_two_workers(local):
    """The waves give every node the same start whatever the worker count."""
    from softnav.rom.build import SnapshotSet, read_snapshots, rotation_copies
    from softnav.rom.local import build_lattice, lattice_levels

    cfg, path, _, model = local
    P, U = read_snapshots(path.parent / "sweep.h5", cfg)
    maps = rotation_copies(cfg, model.mesh.points)
    levels = lattice_levels(cfg.robot.u_max_kpa, [0.0, 1.0])
    one = build_lattice(model, SnapshotSet(P, U, maps), levels, maps, cfg=cfg, workers=1)
    two = build_lattice(model, SnapshotSet(P, U, maps), levels, maps, cfg=cfg, workers=2)
    assert one.index.tolist() == two.index.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 1], [1, 1, 1]]
    np.testing.assert_allclose(one.u, two.u, atol=1e-9)
    np.testing.assert_allclose(one.du, two.du, atol=1e-9)


@pytest.fixture(scope="module")
def hyper(local, tmp_path_factory):
    """(cfg, LocalRom with ECSW, the same lattice's LocalRom with every cell) on 3 levels."""
    from softnav.config import Config
    from softnav.stages.base import RunContext
    from softnav.stages.rom import build_rom_file, load_rom

    cfg0, path0, _, _ = local
    raw = cfg0.model_dump()
    raw["rom"] = {"lattice_levels": [0.0, 0.5, 1.0], "validation_points": 0}
    cfg = Config.model_validate(raw)  # local_ecsw_tolerance: its default
    assert cfg.rom.local_ecsw_tolerance is not None
    folder = tmp_path_factory.mktemp("local_ecsw")
    build_rom_file(cfg, path0.parent / "sweep.h5", folder / "rom.h5", RunContext())
    rom, model, data = load_rom(cfg, folder / "rom.h5")
    assert data.arrays["box_index"].tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 1], [1, 1, 1]]
    raw["rom"]["local_ecsw_tolerance"] = None
    full_cfg = Config.model_validate(raw)
    build_rom_file(full_cfg, path0.parent / "sweep.h5", folder / "full.h5", RunContext())
    full, _, _ = load_rom(full_cfg, folder / "full.h5")
    return cfg, rom, full, model


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_box_ecsw_samples_few_cells_and_stays_near_every_cell(hyper):
    """The hyper-reduced model against the same boxes with every cell (what it
    approximates): measured 0.004-0.011 mm over these points with 305-346 of the 552
    cells (8-node Q1/P0 cells, hoop rings), 0.005-0.012 mm with 272-301 (20-node P1 cells,
    the wrap's fibre points); the bound is ~5x that (a wrong weight or cell map is
    millimetres off)."""
    cfg, rom, full, model = hyper
    sizes = [len(ids) for ids, _ in rom.boxes.values()]
    assert len(rom.boxes) == 8 and max(sizes) < len(model.conn)
    rng = np.random.default_rng(4)
    errs = []
    for p in rng.uniform(0.0, cfg.robot.u_max_kpa, size=(4, 3)):
        a = rom.newton(cfg.solver).solve(p)
        b = full.newton(cfg.solver).solve(p)
        assert a.converged and b.converged
        errs.append(float(np.linalg.norm(a.pose.position_mm - b.pose.position_mm)))
    assert max(errs) < 0.05, errs


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_rotated_box_samples_give_the_rotated_solution(hyper):
    """Box (0, 0, 1)'s sample is box (1, 0, 0)'s rotated (cell maps): the solution at the
    rolled pressures is the rotated solution, tip position R_k x."""
    from softnav.sweep.grid import rotation_z

    cfg, rom, _, _ = hyper
    p = np.array([12.0, 7.0, 40.0])
    a = rom.newton(cfg.solver).solve(p).pose
    for k in (1, 2):
        b = rom.newton(cfg.solver).solve(np.roll(p, k)).pose
        R = rotation_z(2 * np.pi * k / 3)
        np.testing.assert_allclose(b.position_mm, R @ a.position_mm, atol=1e-6)
        np.testing.assert_allclose(b.axis, R @ a.axis, atol=1e-8)


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_quadratic_faces_are_the_pressure_faces_exactly(local):
    """The discrete follower load on the 8-node faces (3 x 3 Gauss points) is a quadratic
    form of the nodal positions: the polynomial equals the faces' own load and load
    stiffness at states far from the expansion point."""
    from softnav.rom.sampled import FaceFamily, QuadraticFaces

    _, _, rom, model = local
    rm, u0, B = rom.cell_model((1, 2, 0))
    rng = np.random.default_rng(9)
    for k in range(3):
        poly = rm.faces[k]
        assert isinstance(poly, QuadraticFaces)
        ref = FaceFamily(model, k, np.arange(len(model.mesh.pressure_faces[k])), B, np.ones(poly.E), u0)
        for _ in range(3):
            q = rng.normal(size=B.shape[1]) * 5.0  # mm per mode
            ref.p_mpa = poly.p_mpa = 0.03
            a, Ka = np.zeros(B.shape[1]), np.zeros((B.shape[1],) * 2)
            b, Kb = np.zeros_like(a), np.zeros_like(Ka)
            ref.add(q, a, Ka, True)
            poly.add(q, b, Kb, True)
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * np.abs(a).max())
            np.testing.assert_allclose(Kb, Ka, rtol=1e-9, atol=1e-12 * np.abs(Ka).max())


@pytest.mark.slow  # the local model's lattice sweep (module fixture)
def test_rom_plant_and_online_jacobian_run_on_the_local_model(hyper):
    """The live parts take the local model as they take the global one: the plant's warm
    sequence across boxes gives the model's cold solves, its displacement is a full field,
    and the online Jacobian's sensitivities are the model's."""
    from softnav.control.online import OnlineRomSensitivities
    from softnav.plant.robot import LinearPlant
    from softnav.plant.rom_plant import RomPlant

    cfg, rom, _, model = hyper
    plant = RomPlant(rom, cfg.solver, LinearPlant(), tolerance_kpa=0.05)
    path = np.array([[0.0, 0.0, 0.0], [8.0, 2.0, 0.0], [30.0, 6.0, 3.0], [22.0, 34.0, 16.0], [45.0, 20.0, 50.0]])
    for p in path:
        pos, _ = plant.tip_pose(p)
        ref = rom.newton(cfg.solver).solve(p).pose
        assert np.linalg.norm(pos - ref.position_mm) < 2e-3
    assert plant.displacement().shape == model.u.shape
    online = OnlineRomSensitivities(rom, cfg.solver)
    out = online(path[-1])
    assert out is not None
    dpos, _ = out
    ref = rom.newton(cfg.solver).solve(path[-1], with_sensitivity=True)
    # two equilibria reached from different starts agree to the Newton tolerance; their
    # tangents (taken at the last iterate, tension-only rings) to ~0.2 % (measured: 0.7-2.1e-3
    # relative on the large entries, 8e-5 absolute on the smallest)
    np.testing.assert_allclose(dpos, ref.dpos_du, rtol=5e-3, atol=1e-4)
