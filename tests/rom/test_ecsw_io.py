"""ECSW's NNLS against scipy's, rom.h5 round trip and refusals, the CLI's one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from softnav.errors import InputError
from softnav.io import schema
from softnav.rom.build import rom_hash
from softnav.rom.ecsw import nnls_sparse


def test_nnls_at_zero_tolerance_is_the_nnls_optimum():
    from scipy.optimize import nnls

    rng = np.random.default_rng(0)
    G = rng.normal(size=(60, 25))
    b = G @ np.abs(rng.normal(size=25)) + 0.1 * rng.normal(size=60)
    w, rel = nnls_sparse(G, b, 1e-12)
    w_ref, r_ref = nnls(G, b)
    assert np.all(w >= 0)
    assert rel == pytest.approx(r_ref / np.linalg.norm(b), rel=1e-8, abs=1e-12)
    np.testing.assert_allclose(w, w_ref, atol=1e-8)


def test_nnls_stops_at_the_tolerance_with_a_sparse_sample():
    """Columns that are sums of a few 'true' columns: a loose tolerance needs few of them."""
    rng = np.random.default_rng(1)
    base = rng.normal(size=(200, 5))
    G = base[:, rng.integers(0, 5, size=120)] * rng.uniform(0.5, 1.5, size=120) + 1e-3 * rng.normal(size=(200, 120))
    b = G.sum(1)
    w, rel = nnls_sparse(G, b, 1e-2)
    assert rel <= 1e-2
    assert np.linalg.norm(G @ w - b) / np.linalg.norm(b) == pytest.approx(rel)
    assert 0 < np.count_nonzero(w) <= 20


def _rom_data(n_nodes: int, cfg_hash: str) -> schema.RomData:
    rng = np.random.default_rng(0)
    nd = 3 * n_nodes
    arrays = {
        "basis": np.linalg.qr(rng.normal(size=(nd, 4)))[0],
        "offset_mm": np.zeros(nd),
        "singular_values": np.array([3.0, 2.0, 1.0, 0.5]),
        "hexes": np.array([0, 5]),
        "hex_weights": np.array([1.5, 2.0]),
        "fibre_points": np.array([1]),
        "fibre_point_weights": np.array([3.0]),
        "validation_pressure_kpa": np.zeros((2, 3)),
        "validation_tip_error_mm": np.array([0.1, 0.2]),
        "validation_axis_error_deg": np.array([0.1, 0.3]),
        "interior_pressure_kpa": np.ones((1, 3)),
    }
    attrs = {
        "config_sha256": cfg_hash,
        "sweep_sha256": "s" * 64,
        "mesh_sha256": "m" * 64,
        "element": "hex20p1",
        "law": "neo_hooke",
        "n_chambers": 3,
        "basis_size": 4,
        "ecsw_tolerance": 1e-3,
        "errors_json": json.dumps({"pod_max_node_error_mm": 0.01}),
    }
    faces = [np.array([0, 2]), np.array([1]), np.array([3])]
    return schema.RomData(arrays, faces, [np.ones(2), np.ones(1), np.ones(1)], attrs)


def test_rom_file_round_trip_and_refusals(tmp_path, ci_config):
    path = tmp_path / "rom.h5"
    data = _rom_data(10, rom_hash(ci_config))
    schema.write_rom(path, data)
    back = schema.read_rom(path)
    for k, v in data.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    for a, b in zip(back.faces, data.faces):
        np.testing.assert_array_equal(a, b)
    assert back.attrs["config_sha256"] == rom_hash(ci_config)
    assert schema.read_stamp(path, "rom").kind == "rom"
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = schema.SCHEMA_VERSION + 1
    v = schema.SCHEMA_VERSION
    with pytest.raises(InputError, match=f"expected a softnav 'rom' file of schema version {v}"):
        schema.read_rom(path)
    with pytest.raises(InputError, match=f"expected a softnav 'sweep' file of schema version {v}, found kind='rom'"):
        schema.read_sweep(tmp_path / "rom.h5")
    with pytest.raises(ValueError, match="missing"):
        schema.write_rom(tmp_path / "bad.h5", schema.RomData({}, [], [], {}))


def test_cli_refuses_a_rom_of_another_config_and_a_sweep_without_snapshots(tmp_path, ci_config):
    from softnav.cli import app
    from softnav.config import Config
    from softnav.sweep.engine import sweep_hash

    root = Path(__file__).resolve().parents[2]
    ci = root / "configs" / "ci.yaml"
    rom = tmp_path / "rom.h5"
    schema.write_rom(rom, _rom_data(10, "0" * 64))
    runner = CliRunner()
    res = runner.invoke(app, ["solve", str(ci), "-p", "10,0,0", "--rom", str(rom)])
    assert res.exit_code == 2
    assert f"{rom}: a reduced model of another config" in res.output
    assert len(res.output.strip().splitlines()) == 1
    # a sweep of this config without displacements
    cfg = Config.model_validate(ci_config.model_dump())
    sweep = tmp_path / "sweep.h5"
    samples = {
        name: np.zeros((1, *(3 if d == "N" else d for d in shape)), dtype=dt)
        for name, (dt, shape) in schema.SWEEP_FIELDS.items()
    }
    schema.write_sweep(sweep, schema.SweepData(samples, {"config_sha256": sweep_hash(cfg)}))
    res = runner.invoke(app, ["rom", str(ci), "--sweep", str(sweep), "-o", str(tmp_path / "out.h5")])
    assert res.exit_code == 2
    assert "no displacement snapshots; set sweep.store_displacements: true" in res.output
    assert not (tmp_path / "out.h5").exists()
    # a sweep of another config
    schema.write_sweep(sweep, schema.SweepData(samples, {"config_sha256": "f" * 64}))
    res = runner.invoke(app, ["rom", str(ci), "--sweep", str(sweep), "-o", str(tmp_path / "out.h5")])
    assert res.exit_code == 2
    assert "made from another config" in res.output


@pytest.mark.slow  # builds a tiny model (~2 s)
def test_load_rom_refuses_a_file_of_another_element(tmp_path, ci_config):
    """A rom.h5 of the 8-node Q1/P0 element (an earlier softnav's) is refused by name, not
    evaluated on the 20-node model's arrays."""
    from softnav.config import Config
    from softnav.rom.load import load_rom

    raw = ci_config.model_dump()
    raw["robot"]["divisions"] = {"chamber_segments": 8, "axial_layers": 2, "cap_layers": 1}
    raw["robot"]["geometry"].update(length_mm=20.0, tip_cap_mm=4.0)
    cfg = Config.model_validate(raw)
    data = _rom_data(10, rom_hash(cfg))
    data.attrs.update(element="q1p0", model_kind="local")
    data.arrays.update({name: np.zeros(0) for name in schema.LOCAL_ROM_FIELDS})
    path = tmp_path / "rom.h5"
    schema.write_rom(path, data)
    with pytest.raises(InputError, match=r"element = 'q1p0', the model's is 'hex20p1'"):
        load_rom(cfg, path)
