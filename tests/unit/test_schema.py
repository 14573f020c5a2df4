"""softnav.io.schema: round trips of every file kind, kind/version refusal, atomic writes."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from softnav.errors import InputError
from softnav.io import schema
from softnav.mesh.build import Mesh
from softnav.plant.synthetic import pcc_sweep_data


def _mesh() -> Mesh:
    rng = np.random.default_rng(0)
    return Mesh(
        points=rng.uniform(0.0, 10.0, (12, 3)),
        hexes=np.arange(8, dtype=np.int64)[None, :],
        hex_part=np.zeros(1, np.int32),
        hex_sector=np.ones(1, np.int32),
        hex_layer=np.zeros(1, np.int32),
        wrap_faces=np.array([[0, 1, 2, 3, 4, 5, 6, 7], [2, 3, 4, 5, 6, 7, 8, 9]], np.int64),
        wrap_chamber=np.array([0, 1], np.int32),
        wrap_density_mm=np.array([0.5, 0.25]),
        base_nodes=np.array([0, 1, 2, 3], np.int64),
        tip_nodes=np.array([4, 5, 6, 7], np.int64),
        pressure_faces=[np.array([[0, 1, 2, 3]], np.int64), np.array([[4, 5, 6, 7], [0, 1, 5, 4]], np.int64)],
        n_chambers=2,
        info={"cap_z_mm": 60.0, "section_nodes": 9},
    )


def _lookup(m: int = 5, n: int = 3) -> schema.LookupData:
    rng = np.random.default_rng(1)
    samples = {}
    for name, (dtype, trailing) in schema.LOOKUP_FIELDS.items():
        shape = (m, *(n if d == "N" else d for d in trailing))
        samples[name] = rng.uniform(0, 1, shape) > 0.5 if dtype == "bool" else rng.normal(size=shape)
    attrs = {
        "config_sha256": "c" * 64,
        "cavity_json": '{"shape": "sphere"}',
        "cavity_sha256": "a" * 64,
        "sweep_config_sha256": "b" * 64,
        "sweep_mesh_sha256": "d" * 64,
        "sweep_samples_sha256": "e" * 64,
        "u_max_kpa": 55.0,
        "n_chambers": n,
    }
    return schema.LookupData(samples=samples, attrs=attrs)


def _track(t: int = 4, n: int = 3) -> schema.TrackData:
    rng = np.random.default_rng(2)
    steps = {}
    for name, (dtype, trailing) in schema.TRACK_FIELDS.items():
        shape = (t, *(n if d == "N" else d for d in trailing))
        if dtype == "str":
            steps[name] = np.array([f"{name}-{k}" for k in range(t)], dtype=object)
        else:
            steps[name] = rng.normal(size=shape).astype(dtype)
    events = {
        "time_s": np.array([0.0, 0.5]),
        "device": np.array(["host", "pump"], dtype=object),
        "kind": np.array(["start", "alarm"], dtype=object),
        "detail": np.array(["", "WATCHDOG: µ"], dtype=object),
    }
    attrs = {
        "config_sha256": "f" * 64,
        "lookup_sha256": "1" * 64,
        "truth_sha256": "",
        "link": "pty",
        "status": "completed",
        "message": "",
        "rate_hz": 20.0,
        "u_max_kpa": 55.0,
        "n_chambers": n,
        "trajectory_points": t + 1,
    }
    return schema.TrackData(steps=steps, events=events, attrs=attrs)


def _same_arrays(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k, v in a.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(b[k]), err_msg=k)


def _stamp_ok(path, kind: str, config_sha256: str) -> None:
    st = schema.read_stamp(path, kind)
    assert (st.kind, st.schema_version, st.config_sha256) == (kind, schema.SCHEMA_VERSION, config_sha256)
    assert st.softnav_version


# ------------------------------------------------------------------ round trips


def test_mesh_round_trip(tmp_path):
    mesh, path = _mesh(), tmp_path / "mesh.h5"
    digest = schema.write_mesh(path, mesh, "m" * 64)
    back = schema.read_mesh(path)
    assert digest == schema.mesh_sha256(mesh) == schema.mesh_sha256(back)
    for name in schema.MESH_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(mesh, name), err_msg=name)
    assert len(back.pressure_faces) == 2 and all(
        np.array_equal(a, b) for a, b in zip(back.pressure_faces, mesh.pressure_faces)
    )
    assert back.n_chambers == 2 and back.info == mesh.info
    _stamp_ok(path, "mesh", "m" * 64)
    assert schema.read_stamp(path, "mesh").attrs["mesh_sha256"] == digest


@pytest.mark.parametrize("stream", [False, True])
def test_sweep_round_trip(tmp_path, stream):
    data = pcc_sweep_data(55.0, 3)
    solved = int(data.attrs["n_solved"])
    disp = np.random.default_rng(3).normal(size=(solved, 7, 3)).astype("f4")
    if stream:  # the writer also takes a stream of rows (the sweep assembles from its journal)

        class Rows:
            shape = disp.shape

            def rows(self):
                yield from enumerate(disp)

        data.displacement_mm = Rows()
    else:
        data.displacement_mm = disp
    path = tmp_path / "sweep.h5"
    schema.write_sweep(path, data)
    back = schema.read_sweep(path, displacements=True)
    _same_arrays(back.samples, {k: np.asarray(v, dtype=schema.SWEEP_FIELDS[k][0]) for k, v in data.samples.items()})
    np.testing.assert_array_equal(back.displacement_mm, disp)
    assert schema.read_sweep(path).displacement_mm is None
    assert back.attrs["n_solved"] == solved and back.attrs["mesh_sha256"] == "synthetic-pcc"
    np.testing.assert_array_equal(back.attrs["grid_levels_kpa"], data.attrs["grid_levels_kpa"])
    _stamp_ok(path, "sweep", "synthetic")


def test_sweep_holdout_round_trip_and_errors(tmp_path):
    """/holdout: empty without held-out points; with them, written and read back; the table's
    error there (softnav.sweep.holdout) against the constant-curvature map's exact poses
    (the sweep's samples are of that map) is within the Hermite table's error on its grid."""
    from softnav.geometry.frames import pcc_sweep
    from softnav.sweep.holdout import summary, table_errors

    data = pcc_sweep_data(55.0, 9)
    path = tmp_path / "sweep.h5"
    schema.write_sweep(path, data)
    empty = schema.read_sweep(path).holdout
    assert set(empty) == set(schema.HOLDOUT_FIELDS) and all(len(v) == 0 for v in empty.values())
    assert empty["pressure_kpa"].shape == (0, 3) and empty["dpos_du"].shape == (0, 3, 3)
    P = np.array([[20.0, 7.0, 0.0], [3.0, 0.0, 41.0], [0.0, 0.0, 0.0]])
    pos, axis, dpos, daxis = pcc_sweep(P)
    hold = {"pressure_kpa": P, "tip_position_mm": pos, "tip_axis": axis, "dpos_du": dpos, "daxis_du": daxis,
            "converged": np.array([True, True, False]), "newton_iterations": np.array([4, 5, 25])}  # fmt: skip
    e_pos, e_axis = table_errors(data.samples, hold)
    assert np.isnan(e_pos[2]) and np.isnan(e_axis[2])  # not converged: no error
    assert 0 < e_pos[0] < 0.05 and 0 < e_pos[1] < 0.05  # 6.9 kPa steps, O(h^4)
    hold.update(table_position_error_mm=e_pos, table_axis_error_deg=e_axis)
    data.holdout = hold
    data.attrs.update(summary(e_pos, e_axis))
    schema.write_sweep(path, data)
    back = schema.read_sweep(path)
    for name in schema.HOLDOUT_FIELDS:
        np.testing.assert_array_equal(back.holdout[name], hold[name])
    assert back.attrs["holdout_points"] == 3 and back.attrs["holdout_converged"] == 2
    assert back.attrs["holdout_position_max_mm"] == pytest.approx(np.nanmax(e_pos))
    assert back.attrs["holdout_position_rms_mm"] == pytest.approx(np.sqrt(np.mean(e_pos[:2] ** 2)))


def test_lookup_round_trip(tmp_path):
    data, path = _lookup(), tmp_path / "lookup.h5"
    schema.write_lookup(path, data)
    back = schema.read_lookup(path)
    _same_arrays(back.samples, data.samples)
    for k, v in data.attrs.items():
        assert back.attrs[k] == v, k
    assert back.cavity == {"shape": "sphere"}
    _stamp_ok(path, "lookup", "c" * 64)


def test_track_round_trip(tmp_path):
    data, path = _track(), tmp_path / "track.h5"
    schema.write_track(path, data)
    back = schema.read_track(path)
    assert back.n_steps == 4
    for name in schema.TRACK_FIELDS:
        np.testing.assert_array_equal(np.asarray(back.steps[name]), np.asarray(data.steps[name]), err_msg=name)
    for name in schema.TRACK_EVENT_FIELDS:
        np.testing.assert_array_equal(np.asarray(back.events[name]), np.asarray(data.events[name]), err_msg=name)
    for k, v in data.attrs.items():
        assert back.attrs[k] == v, k
    _stamp_ok(path, "track", "f" * 64)


# ------------------------------------------------------------- kind / version refusal


def _write_all(folder) -> dict:
    paths = {k: folder / f"{k}.h5" for k in schema.KINDS}
    schema.write_mesh(paths["mesh"], _mesh(), "m" * 64)
    schema.write_sweep(paths["sweep"], pcc_sweep_data(55.0, 3))
    schema.write_lookup(paths["lookup"], _lookup())
    schema.write_track(paths["track"], _track())
    schema.write_probe(paths["probe"], _probe_data())
    return paths


READERS = {
    "mesh": schema.read_mesh,
    "sweep": schema.read_sweep,
    "lookup": schema.read_lookup,
    "track": schema.read_track,
    "probe": schema.read_probe,
}


def test_every_reader_refuses_another_kind(tmp_path):
    paths = _write_all(tmp_path)
    for want, reader in READERS.items():
        for got, path in paths.items():
            if got == want:
                reader(path)
                continue
            with pytest.raises(InputError) as exc:
                reader(path)
            msg = str(exc.value)
            v = schema.SCHEMA_VERSION
            assert str(path) in msg and f"expected a softnav '{want}' file of schema version {v}" in msg
            assert f"found kind='{got}', schema_version={v}" in msg


@pytest.mark.parametrize("kind", schema.KINDS)
def test_every_reader_refuses_another_schema_version(tmp_path, kind):
    path = _write_all(tmp_path)[kind]
    v = schema.SCHEMA_VERSION
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = v + 1
    with pytest.raises(
        InputError,
        match=rf"{kind}\.h5: expected a softnav '{kind}' file of schema version {v}, "
        rf"found kind='{kind}', schema_version={v + 1}",
    ):
        READERS[kind](path)
    with pytest.raises(InputError, match=f"schema_version={v + 1}"):
        schema.read_stamp(path, kind)


def test_readers_refuse_foreign_and_missing_files(tmp_path):
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_group("track")["time_s"] = np.arange(3.0)
    with pytest.raises(InputError, match="found kind=None, schema_version=None"):
        schema.read_track(foreign)
    text = tmp_path / "text.h5"
    text.write_text("not hdf5")
    with pytest.raises(InputError, match=r"text\.h5: not a readable HDF5 file"):
        schema.read_sweep(text)
    with pytest.raises(InputError, match=r"nope\.h5: no such file"):
        schema.read_mesh(tmp_path / "nope.h5")


def test_damaged_files_name_the_file(tmp_path):
    paths = _write_all(tmp_path)
    for kind, dataset in (("mesh", "mesh/points"), ("track", "track/error_mm")):
        with h5py.File(paths[kind], "a") as f:
            del f[dataset]
        with pytest.raises(InputError, match=rf"{kind}\.h5: damaged or incomplete {kind} file"):
            READERS[kind](paths[kind])


# ---------------------------------------------------------------------- atomic writes


def _listing(folder) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_failing_writers_leave_no_temp_file_and_the_destination_unchanged(tmp_path):
    paths = _write_all(tmp_path)
    before = _listing(tmp_path)

    track = _track()
    del track.steps["qp_status"]  # fails after the stamp and the first datasets are written
    with pytest.raises(KeyError):
        schema.write_track(paths["track"], track)

    sweep = pcc_sweep_data(55.0, 3)

    class Broken:  # a displacement stream that dies half-way (a worker crash, a full disk)
        shape = (int(sweep.attrs["n_solved"]), 4, 3)

        def rows(self):
            yield 0, np.zeros((4, 3))
            raise OSError("disk full")

    sweep.displacement_mm = Broken()
    with pytest.raises(OSError, match="disk full"):
        schema.write_sweep(paths["sweep"], sweep)

    mesh = _mesh()
    mesh.info["bad"] = {"not": "storable"}  # h5py refuses a dict attribute, after the datasets
    with pytest.raises(TypeError):
        schema.write_mesh(paths["mesh"], mesh, "m" * 64)

    assert _listing(tmp_path) == before  # no temporary left, no destination changed
    schema.read_track(paths["track"]), schema.read_sweep(paths["sweep"]), schema.read_mesh(paths["mesh"])


def test_atomic_h5_failure_on_a_new_path_leaves_nothing(tmp_path):
    target = tmp_path / "new.h5"
    with pytest.raises(RuntimeError, match="mid-way"), schema.atomic_h5(target) as f:
        f.create_dataset("x", data=np.arange(10))
        assert schema.atomic_path(target).exists() and not target.exists()
        raise RuntimeError("mid-way")
    assert list(tmp_path.iterdir()) == []
    with schema.atomic_h5(target) as f:
        f.attrs["kind"] = "x"
    assert [p.name for p in tmp_path.iterdir()] == ["new.h5"]


def _probe_data(m=5, s=12, n=3) -> schema.ProbeData:
    rng = np.random.default_rng(4)

    def cols(spec, rows):
        out = {}
        for name, (dtype, trailing) in spec.items():
            shape = (rows, *(n if d == "N" else int(d) for d in trailing))
            if dtype == "str":
                out[name] = np.array(["design", "return"] * rows, dtype=object)[:rows]
            else:
                out[name] = (rng.random(shape) * 10).astype(dtype)
        return out

    attrs = {"config_sha256": "a" * 64, "link": "simulated", "status": "completed", "message": "",
             "design": "sobol", "seed": 3, "simulated": 1, "u_max_kpa": 55.0, "n_chambers": n}  # fmt: skip
    points, stream = cols(schema.PROBE_FIELDS, m), cols(schema.PROBE_STREAM_FIELDS, s)
    return schema.ProbeData(points=points, stream=stream, attrs=attrs)


def test_probe_round_trip(tmp_path):
    data = _probe_data()
    schema.write_probe(tmp_path / "probe.h5", data)
    back = schema.read_probe(tmp_path / "probe.h5")
    assert back.n_points == 5
    for name in schema.PROBE_FIELDS:
        assert np.array_equal(back.points[name], data.points[name]), name
    for name in schema.PROBE_STREAM_FIELDS:
        assert np.array_equal(back.stream[name], data.stream[name]), name
    assert back.attrs["design"] == "sobol" and back.attrs["config_sha256"] == "a" * 64


def test_probe_writer_refuses_a_wrong_shape_before_writing(tmp_path):
    data = _probe_data()
    data.points["tip_axis"] = data.points["tip_axis"][:, :2]
    with pytest.raises(ValueError, match="tip_axis"):
        schema.write_probe(tmp_path / "probe.h5", data)
    assert not (tmp_path / "probe.h5").exists()
