"""The shared check of tests/rom/test_sampled.py and test_reduced.py: a reduced model with
every cell, fibre point and face sampled at weight 1 is the Galerkin projection of the full
model, R = Phi_a^T r_a, K = Phi_a^T K_aa Phi_a, L = Phi^T loads (a the free dofs)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def assert_projected_full_model(rom, model, q, pressure_kpa, tol: float, state_check: Callable | None = None) -> None:
    """``rom`` (its ``basis`` Phi, its ``offset``) at reduced coordinates ``q`` against
    ``model`` at u = offset + Phi q (its consistent cell pressures, ``set_displacement``),
    to ``tol`` of each quantity's largest entry (the loads to tol / 10). ``state_check``
    (model) -> None runs on the full state first. The model is left at rest."""
    Phi = rom.basis
    R, K, L = rom.residual(q, pressure_kpa)
    model.set_displacement((rom.offset + Phi @ q).reshape(-1, 3))
    try:
        if state_check is not None:
            state_check(model)
        r, Kf, loads = model.residual(np.asarray(pressure_kpa) * 1e-3, 1.0)
        a = model.active
        Pa = Phi[a]
        np.testing.assert_allclose(R, Pa.T @ r[a], rtol=0, atol=tol * np.abs(R).max())
        Kp = Pa.T @ (Kf[a][:, a] @ Pa)
        np.testing.assert_allclose(K, Kp, rtol=0, atol=tol * np.abs(Kp).max())
        np.testing.assert_allclose(L, Phi.T @ np.column_stack(loads), rtol=0, atol=0.1 * tol * np.abs(L).max())
    finally:
        model.set_displacement(np.zeros_like(model.u))
