"""The host-side safety check of a pressure command, before anything is sent to the pump.

These are real checks that raise :class:`softnav.errors.SafetyError`; they never rely on
``assert`` (which ``python -O`` strips). The pump firmware checks every setpoint again
on its side (:mod:`softnav.plant.pump`).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from softnav.errors import SafetyError

__all__ = ["check_command", "safe_command"]

log = logging.getLogger(__name__)


def check_command(u: np.ndarray, u_max_kpa: float) -> np.ndarray:
    """``u`` as a float array if every entry is finite and in ``[0, u_max_kpa]``.

    Parameters
    ----------
    u : (n,) float
        Chamber pressures, kPa.
    u_max_kpa : float
        Largest allowed pressure; must be finite and > 0.

    Returns
    -------
    (n,) float

    Raises
    ------
    SafetyError
        If ``u`` is not one-dimensional, has a non-finite entry or leaves the range,
        or if ``u_max_kpa`` is not a finite positive number.
    """
    if not (math.isfinite(u_max_kpa) and u_max_kpa > 0):
        raise SafetyError(f"u_max_kpa must be finite and > 0, got {u_max_kpa}")
    arr = np.asarray(u, dtype=float)
    if arr.ndim != 1:
        raise SafetyError(f"command must have shape (n,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise SafetyError(f"command {arr.tolist()} is not finite")
    if np.any(arr < 0.0) or np.any(arr > u_max_kpa):
        raise SafetyError(f"command {arr.tolist()} outside [0, {u_max_kpa}] kPa")
    return arr


def safe_command(u: np.ndarray, u_max_kpa: float, fallback: np.ndarray | None = None) -> np.ndarray:
    """The command to send: ``u`` clipped to ``[0, u_max_kpa]``, then checked.

    Parameters
    ----------
    u : (n,) float
        The controller's command, kPa.
    u_max_kpa : float
    fallback : (n,) float, optional
        Sent instead of a non-finite ``u`` (e.g. the previous command). Without it a
        non-finite ``u`` raises.

    Returns
    -------
    (n,) float
        Finite, within ``[0, u_max_kpa]`` (checked by :func:`check_command`).

    Raises
    ------
    SafetyError
        Non-finite ``u`` without a fallback, a non-finite fallback, a bad ``u_max_kpa``.
    """
    arr = np.asarray(u, dtype=float)
    if not np.all(np.isfinite(arr)):
        if fallback is None:
            raise SafetyError(f"command {arr.tolist()} is not finite")
        log.warning("non-finite command %s replaced by the previous one", arr.tolist())
        arr = np.asarray(fallback, dtype=float)
    return check_command(np.clip(arr, 0.0, u_max_kpa), u_max_kpa)
