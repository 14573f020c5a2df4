"""Tip frames: the minimal rotation from the rest axis, and a constant-curvature pose model.

The virtual camera frame L (paper Sec. III.B) sits at the tip with ``z_L`` along
the tip axis.  Its ``x_L, y_L`` are the rest frame's ``e_x, e_y`` carried by the
*minimal* rotation (Rodrigues, about ``e_z x n``) that takes the rest axis ``e_z``
to the tip axis ``n``::

    R(n) = I + [v]_x + [v]_x^2 / (1 + c),   v = e_z x n,  c = e_z . n

``R`` is smooth in ``n`` on the whole sphere except at ``n = -e_z`` (180 degree
bending), where the rotation axis is undefined and the frame would flip.  That
pose lies outside any soft-robot workspace; it is flagged when
``|n + e_z| < SINGULAR_TOL`` (i.e. within about 1e-6 rad of the singularity).
"""

from __future__ import annotations

import numpy as np

#: Rest axis of the robot (base at the origin, pointing up).
REST_AXIS = np.array([0.0, 0.0, 1.0])
#: Distance |n + e_z| below which the tip frame is declared singular.
SINGULAR_TOL = 1e-6


def _as_axes(axes: np.ndarray, name: str = "axes") -> np.ndarray:
    arr = np.asarray(axes, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    norm = np.linalg.norm(arr, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm < 1e-12):
        raise ValueError(f"{name} must be finite non-zero vectors")
    return arr / norm[:, None]


def tip_frames(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera frames for a batch of tip axes (minimal rotation from ``e_z``).

    Parameters
    ----------
    axes : (n, 3) float
        Tip axes (normalised here).

    Returns
    -------
    rotations : (n, 3, 3) float
        Columns are ``x_L, y_L, z_L`` in world coordinates; NaN where singular.
    singular : (n,) bool
        True within ``SINGULAR_TOL`` of ``axis = -e_z``.
    """
    n = _as_axes(axes)
    singular = np.linalg.norm(n + REST_AXIS, axis=1) < SINGULAR_TOL
    c = n[:, 2]
    # v = e_z x n = (-n_y, n_x, 0); R = I + [v]x + [v]x^2 / (1 + c), written out
    nx, ny = n[:, 0], n[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 1.0 / (1.0 + c)
    rot = np.empty((n.shape[0], 3, 3))
    with np.errstate(invalid="ignore"):  # inf * 0 at n = -e_z: overwritten with NaN below
        rot[:, 0, 0] = 1.0 - k * nx * nx
        rot[:, 0, 1] = -k * nx * ny
        rot[:, 1, 1] = 1.0 - k * ny * ny
    rot[:, 1, 0] = rot[:, 0, 1]
    rot[:, 2, 0] = -nx
    rot[:, 2, 1] = -ny
    rot[:, :, 2] = n
    rot[singular] = np.nan
    return rot, singular


def tip_frame(axis: np.ndarray) -> np.ndarray:
    """Camera frame of one tip axis; see :func:`tip_frames`.

    Parameters
    ----------
    axis : (3,) float

    Returns
    -------
    rotation : (3, 3) float
        Columns ``x_L, y_L, z_L``.

    Raises
    ------
    ValueError
        If ``axis`` is not a finite non-zero (3,) vector or lies within
        ``SINGULAR_TOL`` of ``-e_z`` (180 degree bending).
    """
    axis = np.asarray(axis, dtype=float)
    if axis.shape != (3,):
        raise ValueError(f"axis must have shape (3,), got {axis.shape}")
    rot, singular = tip_frames(axis[None])
    if singular[0]:
        raise ValueError(f"tip frame is singular at axis {axis.tolist()} (180 deg bending, axis = -e_z)")
    return rot[0]


def minimal_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rodrigues rotation taking unit ``src`` to unit ``dst`` about ``src x dst``.

    Parameters
    ----------
    src, dst : (3,) float

    Returns
    -------
    rotation : (3, 3) float

    Raises
    ------
    ValueError
        If ``|src + dst| < SINGULAR_TOL`` (antiparallel: the axis is undefined).
    """
    a, b = _as_axes(np.stack([src, dst]), "src/dst")
    if np.linalg.norm(a + b) < SINGULAR_TOL:
        raise ValueError("minimal rotation is undefined for antiparallel vectors")
    v = np.cross(a, b)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + a @ b)


def constant_curvature_tip(bend_rad: np.ndarray, length_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip pose of a constant-curvature arc leaving the origin along ``e_z``.

    The bending vector ``beta = theta (cos psi, sin psi)`` holds the bending
    angle theta and its direction psi; the formulas are written with sinc so
    that they are smooth through the straight pose ``beta = 0``.

    Parameters
    ----------
    bend_rad : (n, 2) float
        Bending vectors (rad).
    length_mm : (n,) float
        Arc lengths.

    Returns
    -------
    position : (n, 3) float
    axis : (n, 3) float
        Unit tangent at the tip.
    """
    beta = np.asarray(bend_rad, dtype=float)
    length = np.asarray(length_mm, dtype=float)
    theta = np.linalg.norm(beta, axis=1)
    sinc = np.sinc(theta / np.pi)  # sin(theta) / theta
    half = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2  # (1 - cos theta) / theta^2
    position = length[:, None] * np.column_stack([half * beta[:, 0], half * beta[:, 1], sinc])
    axis = np.column_stack([sinc * beta[:, 0], sinc * beta[:, 1], np.cos(theta)])
    return position, axis


def pcc_pose_from_pressure(
    pressure_kpa: np.ndarray,
    chamber_angles_deg: tuple[float, ...] = (0.0, 120.0, 240.0),
    bend_rad_per_kpa: float = 2.2 / 60.0,
    length_mm: float = 60.0,
    elongation_mm_per_kpa: float = 0.25,
    nonlinearity: float = 0.3,
) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic smooth pressure-to-pose map of an N-chamber constant-curvature robot.

    A stand-in for the FEM sweep in tests and benchmarks.  Chamber k at angle
    ``phi_k`` pushes the tip away from itself; the bending vector is
    ``beta = -g(|b|) b / |b|`` with ``b = kappa * sum_k u_k (cos phi_k, sin phi_k)``
    and the stiffening law ``g(x) = x / (1 + nonlinearity * x / pi)``, and
    the arc lengthens with the mean pressure.

    Parameters
    ----------
    pressure_kpa : (n, N) float

    Returns
    -------
    position : (n, 3) float
    axis : (n, 3) float
    """
    u = np.atleast_2d(np.asarray(pressure_kpa, dtype=float))
    phi = np.deg2rad(np.asarray(chamber_angles_deg, dtype=float))
    if u.shape[1] != phi.size:
        raise ValueError(f"pressure_kpa must have {phi.size} columns, got shape {u.shape}")
    b = bend_rad_per_kpa * (u @ np.column_stack([np.cos(phi), np.sin(phi)]))
    beta = -b / (1.0 + nonlinearity * np.linalg.norm(b, axis=1, keepdims=True) / np.pi)
    length = length_mm + elongation_mm_per_kpa * u.mean(axis=1)
    return constant_curvature_tip(beta, length)


def paper_grid_pressures(n_per_axis: int = 31, u_max_kpa: float = 60.0, n_chambers: int = 3) -> np.ndarray:
    """The paper's sampling: an ``n x n`` grid over two neighbouring chambers, the others at 0,
    repeated for each of the N rotations (M = N * n^2; 3 * 961 for the paper's robot).

    Returns
    -------
    pressure_kpa : (N * n_per_axis**2, N) float
    """
    g = np.linspace(0.0, u_max_kpa, n_per_axis)
    a, b = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
    blocks = []
    for k in range(n_chambers):
        block = np.zeros((a.size, n_chambers))
        block[:, k], block[:, (k + 1) % n_chambers] = a, b
        blocks.append(block)
    return np.vstack(blocks)


def pcc_sweep(pressure_kpa: np.ndarray, step_kpa: float = 1e-4, **model) -> tuple[np.ndarray, ...]:
    """Poses of :func:`pcc_pose_from_pressure` and their sensitivities (central differences).

    Parameters
    ----------
    pressure_kpa : (M, N) float
    step_kpa : float
        Difference step (truncation error ~ step^2, about 1e-8 relative).
    **model
        Keyword arguments of :func:`pcc_pose_from_pressure`.

    Returns
    -------
    position : (M, 3) float
    axis : (M, 3) float
    dpos_du : (M, 3, N) float
    daxis_du : (M, 3, N) float
    """
    u = np.asarray(pressure_kpa, dtype=float)
    position, axis = pcc_pose_from_pressure(u, **model)
    dpos, daxis = np.empty((*u.shape[:1], 3, u.shape[1])), np.empty((*u.shape[:1], 3, u.shape[1]))
    for k in range(u.shape[1]):
        e = np.zeros(u.shape[1])
        e[k] = step_kpa
        p_plus, n_plus = pcc_pose_from_pressure(u + e, **model)
        p_minus, n_minus = pcc_pose_from_pressure(u - e, **model)
        dpos[:, :, k] = (p_plus - p_minus) / (2.0 * step_kpa)
        daxis[:, :, k] = (n_plus - n_minus) / (2.0 * step_kpa)
    return position, axis, dpos, daxis
