"""The sweep against independent solves, Dask, real kills, mismatched and damaged files."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from softnav.config import load_config
from softnav.errors import InputError
from softnav.fem.model import Model
from softnav.fem.solve import solve_from_rest
from softnav.io.schema import SWEEP_FIELDS, grid_rows, read_sweep
from softnav.mesh.build import build_mesh
from softnav.stages import SWEEP
from softnav.stages.base import RunContext

ROOT = Path(__file__).resolve().parents[2]
CI = ROOT / "configs" / "ci.yaml"
#: Physics datasets must agree to this between runs (mm, unit vectors, mm/kPa); the
#: solver tolerance is ~1e-6 mm, so identical inputs must agree far below it.
ATOL = 1e-8


def _same(a, b, skip=("solve_seconds",)):
    assert a.n_samples == b.n_samples
    for name in SWEEP_FIELDS:
        if name in skip:
            continue
        x, y = a.samples[name], b.samples[name]
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=0, atol=ATOL, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


#: The sweep's mechanics (copies, continuation, resume, retries, held-out points) on a coarse
#: variant of the ci robot: 3 axial layers and 1 cap layer of the 20-node element (the ci
#: mesh has 8 + 2) and a 3 x 3 grid (0, 27.5, 55 kPa). What is tested holds for any mesh
#: and grid; the ci and paper meshes' physics are verified in tests/verification.
N = 3
STEP = 27.5


def _coarse_data() -> dict:
    data = yaml.safe_load(CI.read_text())
    data["name"] = "ci_coarse"
    data["robot"]["divisions"].update({"axial_layers": 3, "cap_layers": 1})
    data["sweep"].update({"points_per_axis": N, "holdout_points": 3})
    return data


@pytest.fixture(scope="module")
def coarse(tmp_path_factory):
    """The coarse config's file (the CLI tests run it in subprocesses)."""
    path = tmp_path_factory.mktemp("config") / "ci_coarse.yaml"
    path.write_text(yaml.safe_dump(_coarse_data()))
    return path


@pytest.fixture(scope="module")
def ci_sweep(coarse, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sweep.h5"
    summary = SWEEP.run(load_config(coarse), {}, out, RunContext(workers=2, resume=False))
    return out, summary


@pytest.fixture(scope="module")
def ci_model(coarse):
    cfg = load_config(coarse)
    return Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)


def test_sweep_file_layout(ci_sweep):
    out, summary = ci_sweep
    d = read_sweep(out)
    n = N
    # unique pressure vectors with at most two neighbouring chambers non-zero:
    # rest + 3 single-chamber axes x (n-1) + 3 chamber pairs x (n-1)^2
    assert d.n_samples == 1 + 3 * (n - 1) + 3 * (n - 1) ** 2
    s = d.samples
    # the grid's n x n rows come first: the triangle j <= i solved, its mirror images derived
    assert (~s["derived"]).sum() == n * (n + 1) // 2 and s["converged"].all()
    assert grid_rows(s).sum() == n * n and s["mirrored"].sum() == n * (n - 1) // 2
    assert s["newton_iterations"][s["derived"]].max() == 0
    assert len({tuple(p) for p in s["pressure_kpa"]}) == d.n_samples
    np.testing.assert_allclose(np.linalg.norm(s["tip_axis"], axis=1), 1.0, atol=1e-12)
    assert s["pressure_kpa"].max() == pytest.approx(55.0) and s["pressure_kpa"].min() == 0.0
    for k in ("config_sha256", "mesh_sha256", "schema_version", "softnav_version"):
        assert k in d.attrs
    assert summary.n_failed == 0
    assert summary.n_samples == d.n_samples and summary.n_points == n * (n + 1) // 2


def test_grid_points_equal_solves_from_rest(ci_sweep, ci_model):
    """Continuation from neighbours reaches the same equilibrium as an independent solve
    from rest (8 load increments): the two paths stop at different last corrections
    (< 1e-3 mm, quadratic convergence), so they agree to ~1e-5 mm; asserted to 1e-4 mm,
    a hundredth of the 0.01 mm the lookup needs."""
    d = read_sweep(ci_sweep[0])
    s = d.samples
    for p in ([55.0, 55.0, 0.0], [55.0, 27.5, 0.0]):
        m = int(np.flatnonzero((s["pressure_kpa"] == p).all(axis=1) & ~s["derived"])[0])
        ref = solve_from_rest(ci_model, p)
        assert ref.converged
        np.testing.assert_allclose(s["tip_position_mm"][m], ref.pose.position_mm, atol=1e-4)
        np.testing.assert_allclose(s["tip_axis"][m], ref.pose.axis, atol=1e-6)


def test_symmetry_copy_equals_direct_solve(ci_sweep, ci_model):
    """A derived sample (chamber 3 pressurised, rotated from a solved chamber-1 point)
    equals solving that pressure directly: the mesh is exactly 3-fold symmetric."""
    s = read_sweep(ci_sweep[0]).samples
    p = [0.0, 27.5, 55.0]
    m = int(np.flatnonzero((s["pressure_kpa"] == p).all(axis=1))[0])
    assert s["derived"][m] and s["rotation_steps"][m] in (1, 2)
    ref = solve_from_rest(ci_model, p, with_sensitivity=True)
    np.testing.assert_allclose(s["tip_position_mm"][m], ref.pose.position_mm, atol=1e-4)
    np.testing.assert_allclose(s["tip_axis"][m], ref.pose.axis, atol=1e-6)
    np.testing.assert_allclose(s["dpos_du"][m], ref.dpos_du, atol=1e-5)
    assert math.isclose(s["steering_deg"][m], ref.pose.steering_deg, abs_tol=1e-6)


def test_mirror_copy_equals_direct_solve(ci_sweep, ci_model):
    """A mirrored grid row ((a, b) from the solved (b, a), across the plane bisecting chambers
    1 and 2) equals solving that pressure directly, pose, sensitivities, chamber volumes and
    the whole displacement field: the mesh is exactly mirror symmetric (checked node by node
    by the sweep) and so is the physics (gravity along the axis)."""
    d = read_sweep(ci_sweep[0], displacements=True)
    s = d.samples
    p = [27.5, 55.0, 0.0]
    m = int(np.flatnonzero((s["pressure_kpa"] == p).all(axis=1))[0])
    assert s["derived"][m] and s["mirrored"][m] and s["rotation_steps"][m] == 0
    assert s["pressure_kpa"][s["source_index"][m]].tolist() == [55.0, 27.5, 0.0]
    ref = solve_from_rest(ci_model, p, with_sensitivity=True)
    np.testing.assert_allclose(s["tip_position_mm"][m], ref.pose.position_mm, atol=1e-4)
    np.testing.assert_allclose(s["tip_axis"][m], ref.pose.axis, atol=1e-6)
    np.testing.assert_allclose(s["tip_rotation"][m], ref.pose.rotation, atol=1e-6)
    np.testing.assert_allclose(s["dpos_du"][m], ref.dpos_du, atol=1e-5)
    np.testing.assert_allclose(s["daxis_du"][m], ref.daxis_du, atol=1e-7)
    assert math.isclose(s["steering_deg"][m], ref.pose.steering_deg, abs_tol=1e-5)
    x = ci_model.mesh.points + ci_model.u
    from softnav.fem.kernels import chamber_volume

    vol = [chamber_volume(x[f]) for f in ci_model.mesh.pressure_faces]
    # two solves stopped at different last corrections (< 3e-3 mm): ~1e-4 mm on the walls,
    # ~0.08 mm^3 on a 750 mm^2 chamber surface
    np.testing.assert_allclose(s["chamber_volume_mm3"][m], vol, rtol=3e-4)
    np.testing.assert_allclose(d.displacement_mm[m], ci_model.u, atol=2e-4)  # float32 storage


def test_sensitivities_match_finite_differences(ci_sweep, ci_model, coarse):
    """Stored d(tip)/du (one back-substitution per chamber on the converged tangent)
    against differences of two independent solves.

    Chamber 2 (k = 1): central difference, step 0.25 kPa. Chamber 3 (k = 2) sits at u = 0,
    where most of its wrap rings are slack (the chamber is squeezed by its neighbour's
    bending) and a few go taut as soon as it is pressurised: the pressure-to-pose map has a
    real kink there (tension-only fibres). The stored sensitivity is the one-sided
    derivative of the converged (slack) state, so it is checked with a step small enough
    to stay on that side, 0.002 kPa, solved to 1e-8 mm."""
    s = read_sweep(ci_sweep[0]).samples
    p0 = np.array([55.0, 27.5, 0.0])
    m = int(np.flatnonzero((s["pressure_kpa"] == p0).all(axis=1))[0])
    cfg = load_config(coarse)
    tight = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver.model_copy(update={"tol_displacement_mm": 1e-8}))
    for k, h, model in ((1, 0.25, ci_model), (2, 0.002, tight)):
        e = np.zeros(3)
        e[k] = h
        lo = np.maximum(p0 - e, 0.0)
        plus, minus = solve_from_rest(model, p0 + e), solve_from_rest(model, lo)
        fd = (plus.pose.position_mm - minus.pose.position_mm) / ((p0 + e - lo)[k])
        fd_axis = (plus.pose.axis - minus.pose.axis) / ((p0 + e - lo)[k])
        # central difference error ~ h^2 * third derivative; one-sided ~ h * second derivative
        tol = 2e-3 if lo[k] < p0[k] - h / 2 else 1e-3
        np.testing.assert_allclose(s["dpos_du"][m][:, k], fd, atol=tol * 10, rtol=tol)
        np.testing.assert_allclose(s["daxis_du"][m][:, k], fd_axis, atol=tol * 1e-2, rtol=tol * 5)


def test_tip_compliance_of_solved_rotated_and_mirrored_rows_equals_direct_solves(ci_sweep, coarse):
    """Every sample carries the exact tip compliance (the solve's zero tip force); a
    rotated copy's (R C R^T) and a mirrored one's (M C M) equal a direct solve's."""
    from softnav.fem.loads import TipLoad

    cfg = load_config(coarse)
    model = Model.build(build_mesh(cfg.robot), cfg.robot, cfg.solver)
    model.terms.append(TipLoad(model, (0.0, 0.0, 0.0)))
    s = read_sweep(ci_sweep[0]).samples
    assert np.isfinite(s["dpos_df"][s["converged"]]).all() and np.isfinite(s["daxis_df"][s["converged"]]).all()
    for p in ([55.0, 27.5, 0.0], [0.0, 27.5, 55.0], [27.5, 55.0, 0.0]):  # solved, rotated, mirrored
        m = int(np.flatnonzero((s["pressure_kpa"] == p).all(axis=1))[0])
        ref = solve_from_rest(model, p, with_sensitivity=True)
        C = ref.dpos_df
        np.testing.assert_allclose(s["dpos_df"][m], C, atol=2e-4 * np.abs(C).max())
        np.testing.assert_allclose(s["daxis_df"][m], ref.daxis_df, atol=2e-4 * np.abs(ref.daxis_df).max())


def test_rest_chamber_volume_is_the_meshed_prism(ci_sweep, coarse):
    """At rest the chamber volume is the volume of the meshed prism, whose section is the
    ns-gon of the corner nodes plus ns parabolic segments through the midside nodes
    (Archimedes: 2/3 of chord x height each): (ns/2) sin(2t) r^2 + ns (4/3) r^2 sin(t)
    (1 - cos(t)), t = pi/ns, times L - cap."""
    cfg = load_config(coarse)
    g, ns = cfg.robot.geometry, cfg.robot.divisions.chamber_segments
    s = read_sweep(ci_sweep[0]).samples
    rest = int(np.flatnonzero((s["pressure_kpa"] == 0).all(axis=1))[0])
    r, t = g.chamber_inner_radius_mm, math.pi / ns
    section = ns / 2 * math.sin(2 * t) * r**2 + ns * 4 / 3 * r**2 * math.sin(t) * (1 - math.cos(t))
    exact = section * (g.length_mm - g.tip_cap_mm)
    # self weight (-z) compresses the body: the axial strain is at most the base strain
    # rho g L / E (E = 3 mu) = 0.55 %; the volume change is bounded by twice that
    rho_g_l = cfg.robot.material.density_kg_m3 * 9.81 * g.length_mm * 1e-9  # MPa
    bound = 2 * rho_g_l / (3 * cfg.robot.material.shear_modulus_mpa)
    np.testing.assert_allclose(s["chamber_volume_mm3"][rest], exact, rtol=bound)
    assert (s["chamber_volume_mm3"][rest] < exact).all()  # compressed, not inflated
    full = int(np.flatnonzero((s["pressure_kpa"] == [55.0, 0, 0]).all(axis=1))[0])
    assert s["chamber_volume_mm3"][full][0] > 1.1 * exact  # the inflated chamber grows


@pytest.mark.slow  # a two-process Dask cluster's start and the whole sweep on it
def test_dask_cluster_equals_local_run(ci_sweep, coarse, tmp_path):
    distributed = pytest.importorskip("distributed")
    env = {v: "1" for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        ) as cluster:
            out = tmp_path / "dask.h5"
            ctx = RunContext(scheduler=cluster.scheduler_address, resume=False)
            summary = SWEEP.run(load_config(coarse), {}, out, ctx)
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    assert summary.executor == "dask" and summary.workers == 2
    _same(read_sweep(out), read_sweep(ci_sweep[0]))


@pytest.mark.slow  # four `softnav sweep` processes (imports, workers, the sweep resumed to its end)
def test_killed_sweep_resumes_to_the_same_file(ci_sweep, coarse, tmp_path):
    """SIGKILL (and one Ctrl-C) at random moments, then --resume: at most the points in
    flight are recomputed and the final file equals the uninterrupted run's."""
    out = tmp_path / "killed.h5"
    parts = out.with_name(out.name + ".parts")
    cmd = [sys.executable, "-m", "softnav", "sweep", str(coarse), "-o", str(out), "--workers", "2"]
    rng = np.random.default_rng(7)
    journaled = N * (N + 1) // 2 + 3  # the solved grid points and the held-out ones
    seen = []
    for _attempt, sig in enumerate((signal.SIGKILL, signal.SIGINT, signal.SIGKILL)):
        before = len(list(parts.glob("p*.npz"))) if parts.exists() else 0
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        # wait until this run has journaled a new point, then kill after a random delay
        t0 = time.time()
        while time.time() - t0 < 60 and proc.poll() is None:
            if parts.exists() and len(list(parts.glob("p*.npz"))) > before:
                break
            time.sleep(0.05)
        time.sleep(float(rng.uniform(0.0, 1.5)))
        if proc.poll() is None:
            if sig == signal.SIGKILL:
                os.killpg(proc.pid, signal.SIGKILL)  # parent and its workers, no cleanup at all
            else:
                proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
        if sig == signal.SIGINT and proc.returncode is not None and proc.returncode != 0:
            assert proc.returncode == 130, proc.stderr.read().decode()[-2000:]
        seen.append(len(list(parts.glob("p*.npz"))) if parts.exists() else journaled)
        if out.exists():
            break
    assert any(n < journaled for n in seen), f"never interrupted mid-sweep: {seen}"
    finished_early = out.exists()  # the last attempt completed before its signal landed
    final = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr[-2000:]
    if finished_early:
        assert "up to date" in final.stdout
    else:  # every journaled point is reused; only the points in flight were lost
        resumed = int(final.stdout.split("now, ")[1].split(" resumed")[0])
        assert resumed == seen[-1]
    assert not parts.exists()
    _same(read_sweep(out), read_sweep(ci_sweep[0]))


def test_resume_against_other_config_or_mesh_is_refused(ci_sweep, coarse, tmp_path):
    out = tmp_path / "sweep.h5"
    shutil.copy(ci_sweep[0], out)
    data = _coarse_data()
    data["robot"]["material"]["shear_modulus_mpa"] = 0.05
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="different config"):
        SWEEP.run(load_config(other), {}, out, RunContext(workers=0))
    data["robot"]["divisions"]["axial_layers"] = 4
    other.write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="different mesh"):
        SWEEP.run(load_config(other), {}, out, RunContext(workers=0))
    # the same config is recognised as up to date, nothing recomputed
    assert SWEEP.run(load_config(coarse), {}, out, RunContext(workers=0)).up_to_date


def test_damaged_file_is_detected(ci_sweep, tmp_path):
    out = tmp_path / "damaged.h5"
    shutil.copy(ci_sweep[0], out)
    with h5py.File(out, "r") as f:
        ds = f["samples/tip_position_mm"]
        assert ds.fletcher32 and ds.chunks  # checksum-protected chunked storage
        info = ds.id.get_chunk_info(0)
    with open(out, "r+b") as fh:
        fh.seek(info.byte_offset + 8)
        b = fh.read(1)
        fh.seek(info.byte_offset + 8)
        fh.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(InputError, match="damaged"):
        read_sweep(out)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(ci_sweep[0].read_bytes()[: ci_sweep[0].stat().st_size // 2])
    with pytest.raises(InputError):
        read_sweep(truncated)


def test_cli_bad_input_one_line(tmp_path):
    from typer.testing import CliRunner

    from softnav.cli import app

    runner = CliRunner()
    data = yaml.safe_load(CI.read_text())
    data["sweep"]["upper_kpa"] = 80.0
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    r = runner.invoke(app, ["sweep", str(bad), "-o", str(tmp_path / "s.h5")])
    assert r.exit_code == 2 and "u_max_kpa" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["sweep", str(CI), "-o", str(tmp_path / "s.h5"), "--scheduler", "nonsense"])
    assert r.exit_code == 2 and "--scheduler" in r.output
    r = runner.invoke(app, ["sweep", str(CI), "-o", "/proc/forbidden/s.h5"])
    assert r.exit_code == 2 and "/proc/forbidden" in r.output


def test_unreachable_scheduler_is_one_clear_error():
    pytest.importorskip("distributed")
    from softnav.sweep.executors import DaskExecutor

    t0 = time.time()
    with pytest.raises(InputError, match=r"tcp://127\.0\.0\.1:9: cannot reach the Dask scheduler"):
        DaskExecutor("tcp://127.0.0.1:9", timeout_s=2.0)
    assert time.time() - t0 < 30


@pytest.mark.slow  # the fast lane's budget on the 20-node element
def test_retry_ladder_and_failed_points(ci_sweep, coarse, tmp_path, monkeypatch):
    """A point whose continuation fails is retried (alternate neighbour, then from rest)
    and still gives the equilibrium; a point that fails every attempt is stored as not
    converged, with NaN poses and its residual, and the sweep reports it. On the 3-level grid
    (0, 27.5, 55 kPa) without held-out points (the ladder is the grid's), checked against the
    grid sweep's solves at the same pressures."""
    from dataclasses import replace

    from softnav.sweep import worker

    real = worker._attempt
    calls = {}

    def flaky(model, cfg, newton, p, start, *args, **kwargs):
        res = real(model, cfg, newton, p, start, *args, **kwargs)
        key = tuple(np.round(p, 6))
        calls[key] = calls.get(key, 0) + 1
        if key == (27.5, 27.5, 0.0) and calls[key] == 1:
            return replace(res, converged=False, message="injected failure")
        if key == (55.0, 27.5, 0.0):
            return replace(res, converged=False, residual=1.5, message="injected failure")
        return res

    monkeypatch.setattr(worker, "_attempt", flaky)
    out = tmp_path / "retry.h5"
    cfg = load_config(coarse)
    cfg = cfg.model_copy(update={"sweep": cfg.sweep.model_copy(update={"holdout_points": 0})})
    summary = SWEEP.run(cfg, {}, out, RunContext(workers=0, resume=False))
    s, ref = read_sweep(out).samples, read_sweep(ci_sweep[0]).samples

    def row(samples, p):
        return int(np.flatnonzero((samples["pressure_kpa"] == p).all(axis=1))[0])

    m_retry, m_fail = row(s, [27.5, 27.5, 0]), row(s, [55.0, 27.5, 0])
    assert calls[(27.5, 27.5, 0.0)] == 2 and calls[(55.0, 27.5, 0.0)] == 3  # ladder: 1 + 2 retries
    assert s["converged"][m_retry]
    np.testing.assert_allclose(
        s["tip_position_mm"][m_retry], ref["tip_position_mm"][row(ref, [27.5, 27.5, 0])], atol=1e-4
    )
    assert not s["converged"][m_fail] and np.isnan(s["tip_position_mm"][m_fail]).all()
    assert s["residual"][m_fail] == 1.5 and summary.n_failed == 1
    copies = s["derived"] & (s["source_index"] == m_fail)
    assert copies.any() and not s["converged"][copies].any()  # its symmetry copies too
    # the row went on from the last converged state: the next point is a normal result
    m_next = row(s, [55.0, 55.0, 0])
    assert s["converged"][m_next]
    np.testing.assert_allclose(
        s["tip_position_mm"][m_next], ref["tip_position_mm"][row(ref, [55.0, 55.0, 0])], atol=1e-4
    )


def test_a_sweep_without_copies_solves_every_sector(coarse, tmp_path):
    """symmetry_copies false (a calibrated model with unequal chamber gains): the sweep stage
    solves the sectors (0, 1), (1, 2), (2, 0) itself, so the table still covers every chamber
    pair, and the directly solved points of chambers 2 and 3 are those of chamber 1 turned by
    120 and 240 deg about the axis (the mesh is 3-fold symmetric). No held-out points: the
    sectors are the grid's."""
    cfg = load_config(coarse)
    sweep = cfg.sweep.model_copy(update={"levels_kpa": (0.0, 27.5), "symmetry_copies": False, "holdout_points": 0})
    cfg = cfg.model_copy(update={"sweep": sweep})
    summary = SWEEP.run(cfg, {}, tmp_path / "sectors.h5", RunContext(workers=0, resume=False))
    s = read_sweep(tmp_path / "sectors.h5").samples
    got = {tuple(p) for p in s["pressure_kpa"]}
    assert got == {
        (0, 0, 0),
        (27.5, 0, 0),
        (0, 27.5, 0),
        (0, 0, 27.5),
        (27.5, 27.5, 0),
        (0, 27.5, 27.5),
        (27.5, 0, 27.5),
    }
    assert not s["derived"].any() and s["converged"].all() and summary.n_failed == 0
    row = {p: int(np.flatnonzero((s["pressure_kpa"] == p).all(axis=1))[0]) for p in got}
    for k, p, q in (
        (1, (0, 27.5, 27.5), (27.5, 27.5, 0)),
        (2, (27.5, 0, 27.5), (27.5, 27.5, 0)),
        (1, (0, 27.5, 0), (27.5, 0, 0)),
        (2, (0, 0, 27.5), (27.5, 0, 0)),
    ):
        a = 2 * math.pi * k / 3
        turn = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(s["tip_position_mm"][row[p]], turn @ s["tip_position_mm"][row[q]], atol=1e-4)
        np.testing.assert_allclose(s["tip_axis"][row[p]], turn @ s["tip_axis"][row[q]], atol=1e-6)


# ------------------------------------------------------------------ held-out table error


def test_holdout_points_are_fem_solves_and_their_error_is_stored(ci_sweep, ci_model, coarse):
    """The sweep's held-out pressures (sweep.holdout_points, seeded, on the face of the swept
    chambers) are FEM solves: one equals an independent solve from rest; the stored table
    error is the distance of the table's prediction (`softnav solve --table`) from that
    solve, and the file's max / RMS summarise the stored errors."""
    from typer.testing import CliRunner

    from softnav.cli import app

    out, _ = ci_sweep
    d = read_sweep(out)
    h, cfg = d.holdout, load_config(coarse)
    k = cfg.sweep.holdout_points
    assert len(h["pressure_kpa"]) == k == 3 and h["converged"].all()
    P = h["pressure_kpa"]
    assert np.all(P[:, 2] == 0) and np.all((P >= 0) & (P <= 55.0)) and np.all(P[:, 0] >= P[:, 1])
    assert len({tuple(p) for p in np.round(P, 6)}) == k
    i = int(np.argmax(h["table_position_error_mm"]))  # the worst point
    ref = solve_from_rest(ci_model, P[i])
    np.testing.assert_allclose(h["tip_position_mm"][i], ref.pose.position_mm, atol=1e-4)
    p_arg = ",".join(repr(float(v)) for v in P[i])
    res = CliRunner().invoke(app, ["solve", str(coarse), "--pressure", p_arg, "--table", str(out), "--json"])
    assert res.exit_code == 0, res.output
    table = json.loads(res.output)
    err = np.linalg.norm(np.array(table["tip_position_mm"]) - ref.pose.position_mm)
    assert err == pytest.approx(h["table_position_error_mm"][i], abs=1e-4)
    e = h["table_position_error_mm"]
    assert d.attrs["holdout_position_max_mm"] == pytest.approx(e.max())
    assert d.attrs["holdout_position_rms_mm"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert d.attrs["holdout_axis_max_deg"] == pytest.approx(h["table_axis_error_deg"].max())
    # the coarse 3 x 3 grid's 27.5 kPa steps: measured 0.42 mm max (the point nearest a
    # chamber's zero pressure, where its wrap goes taut; the other two 0.013 and 0.011 mm)
    assert 0 < e.max() < 1.0 and 0 < h["table_axis_error_deg"].max() < 1.0
    line = ci_sweep[1].line()
    assert f"table held-out error max {e.max():.3f} mm / {h['table_axis_error_deg'].max():.3f} deg ({k} points)" in line


@pytest.mark.slow  # a FEM solve from rest through the CLI
def test_solve_table_agrees_with_solve(ci_sweep, coarse):
    """`softnav solve --table` against `softnav solve` at a pressure off the grid on a face
    the sweep did not solve (chambers 3 and 1: its rotation copies): the same JSON keys
    (model "table"), the pose within 1.5x the table's held-out error (measured on its own
    face), and the table's sensitivities to the face's chambers the derivatives of its own
    poses (central differences of `--table` solves, 0.01 kPa). How close those are to the
    FEM's depends on the grid: 0.1 % on the ci 5 x 5 grid of the former Q1 element, 11.5 %
    (chamber 1) on this coarse 3 x 3 grid, whose 27.5 kPa steps span the band where a wrap
    goes taut; asserted within 20 %. Off the faces (every
    chamber pressurised) the table is the first-order common-mode rule, not this
    interpolant."""
    from typer.testing import CliRunner

    from softnav.cli import app

    out, _ = ci_sweep

    def table_at(p):
        res = CliRunner().invoke(app, ["solve", str(coarse), "--pressure", p, "--json", "--table", str(out)])
        assert res.exit_code == 0, res.output
        return json.loads(res.output)

    fem = json.loads(CliRunner().invoke(app, ["solve", str(coarse), "--pressure", "30,0,17", "--json"]).output)
    table = table_at("30,0,17")
    assert table["model"] == "table" and fem["model"] == "fem"
    assert set(table) == set(fem) and table["truss_force_n"] is None
    dp = np.linalg.norm(np.subtract(table["tip_position_mm"], fem["tip_position_mm"]))
    cos = float(np.dot(table["tip_axis"], fem["tip_axis"]))
    attrs = read_sweep(out).attrs  # the table's held-out error (its own face; this one is a copy)
    assert dp < 1.5 * attrs["holdout_position_max_mm"]
    assert math.degrees(math.acos(min(cos, 1.0))) < 1.5 * attrs["holdout_axis_max_deg"]
    J = np.array(table["dpos_du_mm_per_kpa"])
    h = 0.01
    for k, (plus, minus) in ((0, ("30.01,0,17", "29.99,0,17")), (2, ("30,0,17.01", "30,0,16.99"))):
        fd = (np.subtract(table_at(plus)["tip_position_mm"], table_at(minus)["tip_position_mm"])) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-4, atol=1e-6)
    Jf = np.array(fem["dpos_du_mm_per_kpa"])
    for k in (0, 2):
        assert np.linalg.norm(J[:, k] - Jf[:, k]) < 0.2 * np.linalg.norm(Jf[:, k])
