"""controller.jacobian: fem_async: the full FEM in a background process, its sensitivities
against an independent solve, and a closed loop that uses them."""

from __future__ import annotations

import time

import numpy as np
import pytest

from softnav.control.async_fem import AsyncFemSensitivities
from softnav.fem.model import Model
from softnav.fem.solve import solve_from_rest
from softnav.io import schema
from softnav.mesh.build import build_mesh
from softnav.stages import TRACK
from softnav.stages.base import RunContext

try:
    from .test_track import _cfg, files
except ImportError:  # tests/ laid out without packages
    from test_track import _cfg, files  # type: ignore[no-redef]  # noqa: F401


def _wait(provider, u, not_before=None, timeout_s=120.0):
    """Call the provider (as the loop does, every few ms) until it returns a result computed
    at ``u`` (newer than ``not_before``)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        got = provider(u)
        fresh = got is not None and provider._latest is not None and np.allclose(provider._latest[0], u)
        if fresh and (not_before is None or got[0] is not not_before):
            return got
        time.sleep(0.01)
    raise AssertionError(f"no FEM result at {u} within {timeout_s} s")


@pytest.mark.slow  # the background FEM process's start (imports, numba, the model) and its solves
def test_async_sensitivities_equal_a_direct_solve(ci_config):
    """From rest, then warm-started to a second state: the sensitivities the background
    process returns are those of an independent solve from rest at the same pressures."""
    model = Model.build(build_mesh(ci_config.robot), ci_config.robot, ci_config.solver)
    with AsyncFemSensitivities(ci_config) as fem:
        for u in (np.array([20.0, 5.0, 0.0]), np.array([24.0, 9.0, 3.0])):
            dpos, daxis = _wait(fem, u)
            ref = solve_from_rest(model, u, with_sensitivity=True)
            np.testing.assert_allclose(dpos, ref.dpos_du, atol=1e-4, rtol=1e-3)
            np.testing.assert_allclose(daxis, ref.daxis_du, atol=1e-6, rtol=1e-3)
        st = fem.stats()
    assert st["updates"] >= 2 and st["failures"] == 0 and st["mean_solve_s"] > 0


@pytest.mark.slow
def test_closed_loop_with_the_async_fem_jacobian(files, ci_config):
    # 11 s at 50 Hz on two loops. The FEM process solves the vented robot before the run
    # (fem.prime, its result not served); the loop's first request is then a warm
    # one-increment solve. Without the prime the first result was a solve from rest on the
    # 20-node mesh (25 Newton iterations, ~5 s idle), and on a busy machine none came in 11 s.
    cfg = _cfg(ci_config, 550, jacobian="fem_async")
    cfg = cfg.model_copy(update={"trajectory": cfg.trajectory.model_copy(update={"loops": 2})})
    out = files / "fem_async.h5"
    info = TRACK.run(cfg, {"lookup": files / "lookup.h5", "truth": files / "truth.h5"}, out, RunContext())
    assert info.status == "completed" and info.steps == 550
    data = schema.read_track(out)
    s, u_max = data.steps, cfg.robot.u_max_kpa
    assert np.all(s["command_kpa"] >= 0) and np.all(s["command_kpa"] <= u_max)
    assert data.attrs["fem_async_updates"] >= 1 and data.attrs["fem_async_failures"] == 0
    assert np.isfinite(data.attrs["fem_async_mean_lag_kpa"]) and data.attrs["fem_async_prime_s"] > 0
    assert set(s["status"]) <= {"ok", "fallback_ls"}
