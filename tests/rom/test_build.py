"""``softnav rom`` end to end on a tiny ci sweep (3 x 3 grid) and a 2-level lattice: the
file, its hashes, the CLI solve with the full-model residual, and the reduced model
against the full FEM at a lattice state (a full FEM state of the lattice: the reduced
solve must find it)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

pytestmark = pytest.mark.slow


def test_rom_stage_builds_a_model_that_reproduces_its_lattice_state(tmp_path, ci_config):
    import yaml

    from softnav.cli import app
    from softnav.config import load_config
    from softnav.io import schema
    from softnav.rom.build import rom_hash
    from softnav.sweep.engine import run_sweep

    raw = yaml.safe_load((Path(__file__).resolve().parents[2] / "configs" / "ci.yaml").read_text())
    raw["sweep"] = {"points_per_axis": 3, "store_displacements": True}
    raw["rom"] = {"lattice_levels": [0.0, 1.0], "validation_points": 1, "local_ecsw_tolerance": None}
    cfg_path = tmp_path / "tiny.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    cfg = load_config(cfg_path)
    sweep = tmp_path / "sweep.h5"
    run_sweep(cfg, sweep, workers=0)
    out = tmp_path / "rom.h5"
    runner = CliRunner()
    res = runner.invoke(app, ["rom", str(cfg_path), "--sweep", str(sweep), "-o", str(out)])
    assert res.exit_code == 0, res.output
    data = schema.read_rom(out)
    assert data.attrs["config_sha256"] == rom_hash(cfg)
    assert data.attrs["model_kind"] == "local"
    errors = json.loads(data.attrs["errors_json"])
    # 2^3 lattice nodes, one per rotation orbit: (8 - 2) / 3 + 2
    assert errors["lattice_nodes_solved"] == 4
    np.testing.assert_allclose(data.arrays["lattice_levels_kpa"], [0.0, 55.0])
    # the CLI solve at the lattice state [55, 55, 55], with the full model's residual at the
    # reconstructed state
    res = runner.invoke(app, ["solve", str(cfg_path), "-p", "55,55,55", "--rom", str(out), "--json", "--full-residual"])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert got["model"] == "rom" and got["converged"]
    assert {"tip_position_mm", "tip_axis", "dpos_du_mm_per_kpa", "daxis_du_per_kpa", "full_residual"} <= set(got)
    full = runner.invoke(app, ["solve", str(cfg_path), "-p", "55,55,55", "--json"])
    ref = json.loads(full.output)
    assert np.linalg.norm(np.subtract(got["tip_position_mm"], ref["tip_position_mm"])) < 0.05
    # a rom.h5 of another config is refused
    raw["rom"]["seed"] = 1
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(raw))
    res = runner.invoke(app, ["solve", str(other), "-p", "55,55,55", "--rom", str(out)])
    assert res.exit_code == 2 and "a reduced model of another config" in res.output
