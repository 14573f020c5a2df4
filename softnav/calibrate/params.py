"""The calibration's parameters: which are free, how they are scaled, and how a parameter
vector maps onto the config and the model.

The full physical vector P (:data:`FEM_NAMES` then :data:`REG_NAMES`) holds every
parameter the forward model takes: the law constants (C10, C01, C20, C30) in MPa, the bulk
modulus K, the fibre modulus E_f (MPa), the N chamber gains, the N pressure offsets
(kPa), each chamber's geometry in absolute terms (:data:`GEOM_KEYS`: core-pin radius,
wall thickness, centre radius in mm, centre angle in deg), the registration rotation
vector w (rad) and translation t (mm), and the coil offset d (mm). The optimiser works on
a scaled vector x (zero at the start) with P = P(x) and an exact dP/dx:

* positive moduli (mu or C10, C01 > 0, K, E_f): P = P0 exp(x), so x is the relative
  change and the moduli stay positive without bounds (LM needs none); a constant that
  starts at 0 (Yeoh C20, C30) is linear, P = P0 + 0.1 C10 x;
* pressure offsets b_k (kPa, chamber k loaded by g_k (p_k - b_k)): linear, x in kPa;
* gains ``absolute``: g = g0 exp(x); ``relative``: g = g0 exp(B z), B (N, N-1) an
  orthonormal basis of the contrasts (columns orthogonal to (1, .., 1)), so the geometric
  mean of g / g0 stays 1 (a common gain is nearly indistinguishable from the shear
  modulus, docs/calibration.md);
* rotation: w = w0 + x deg (x in degrees), translation t = t0 + x mm, coil d = d0 + x mm;
* chamber geometry (``calibrate.geometry``): linear, x in mm (radii, wall) or deg (angle);
  the angles as N - 1 contrasts (their mean is the registration's rotation about the axis
  for an axisymmetric body, so it is held).

With these units one step of x is about as large in every direction (1 = 100 % of a
modulus, 1 deg, 1 mm); least_squares additionally uses ``x_scale='jac'``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softnav.config import Config

__all__ = ["FEM_NAMES", "GEOM_KEYS", "REG_NAMES", "Layout"]

LAW_KEYS = ("c10_mpa", "c01_mpa", "c20_mpa", "c30_mpa")
#: the law constants each law fits (indices into LAW_KEYS)
_LAW_FREE = {"neo_hooke": (0,), "mooney_rivlin": (0, 1), "yeoh": (0, 2, 3)}
REG_NAMES = (
    "rotation_x_deg",
    "rotation_y_deg",
    "rotation_z_deg",
    "translation_x_mm",
    "translation_y_mm",
    "translation_z_mm",
    "coil_offset_mm",
)
DEG = math.pi / 180.0
#: a chamber's geometry entries of P (absolute): core-pin radius, wall thickness and the
#: centre's radius (mm) and angle (deg) (softnav.config.ChamberGeometry adds deviations to
#: the nominal ones: inner_radius_mm, wall_mm, radial_mm, angle_deg)
GEOM_KEYS = ("inner_radius_mm", "wall_mm", "centre_radius_mm", "angle_deg")
#: calibrate.geometry's names -> the GEOM_KEYS entry they free
GEOM_FREE = {"inner_radius": 0, "wall": 1, "radial": 2, "angle": 3}


def geometry_start(n: int) -> int:
    """Index in P of the first chamber-geometry entry (after the law constants, K, E_f, the
    N gains and the N offsets)."""
    return 6 + 2 * n


def fem_size(n: int) -> int:
    """The FEM part of P (geometry included); the registration follows it."""
    return 6 + 6 * n


def geometry_vector(geometry) -> np.ndarray:
    """(N, 4) the absolute chamber geometry (GEOM_KEYS) of a ``robot.geometry``."""
    g, n = geometry, geometry.n_chambers
    out = np.zeros((n, 4))
    for k in range(n):
        c = g.chamber(k)
        out[k] = (
            g.chamber_inner_radius_mm + c.inner_radius_mm,
            g.chamber_outer_radius_mm - g.chamber_inner_radius_mm + c.wall_mm,
            g.pitch_radius_mm + c.radial_mm,
            360.0 * k / n + c.angle_deg,
        )
    return out


def geometry_with(geometry, G: np.ndarray):
    """``geometry`` with the chambers' deviations set to give the absolute (N, 4) ``G``
    (None deviations kept None when G is the nominal)."""
    from softnav.config import ChamberGeometry

    g, n = geometry, geometry.n_chambers
    G0 = geometry_vector(g)
    if np.array_equal(np.asarray(G, float), G0):
        return g  # bit for bit (the round trip of the differences below is not)
    dev = []
    for k in range(n):
        c = g.chamber(k)
        if np.array_equal(G[k], G0[k]):
            dev.append(c)
            continue
        dev.append(
            c.model_copy(
                update={
                    "inner_radius_mm": float(G[k, 0] - g.chamber_inner_radius_mm),
                    "wall_mm": float(G[k, 1] - (g.chamber_outer_radius_mm - g.chamber_inner_radius_mm)),
                    "radial_mm": float(G[k, 2] - g.pitch_radius_mm),
                    "angle_deg": float(G[k, 3] - 360.0 * k / n),
                }
            )
        )
    if g.chambers is None and all(d == ChamberGeometry() for d in dev):
        return g
    return g.model_copy(update={"chambers": tuple(dev)})


def FEM_NAMES(n: int) -> tuple[str, ...]:
    """Names of the FEM part of P for an n-chamber robot."""
    gains = tuple(f"gain_{k + 1}" for k in range(n))
    offsets = tuple(f"offset_{k + 1}_kpa" for k in range(n))
    geom = tuple(f"chamber_{k + 1}_{key}" for k in range(n) for key in GEOM_KEYS)
    return (*LAW_KEYS, "bulk_modulus_mpa", "fibre_modulus_mpa", *gains, *offsets, *geom)


def contrast_basis(n: int) -> np.ndarray:
    """(n, n-1) orthonormal columns orthogonal to (1, ..., 1)."""
    q, _ = np.linalg.qr(np.column_stack([np.ones(n), np.eye(n)[:, : n - 1]]))
    return q[:, 1:n]


@dataclass
class Layout:
    """The free parameters of a calibration and the map x -> P.

    Attributes: ``law`` (the material law), ``n`` chambers, ``P0`` (13 + n + 0,) the
    starting physical vector, ``x_names`` the free coordinates, ``fem_free`` which FEM
    entries of P move (their sensitivities are needed).
    """

    law: str
    n: int
    P0: np.ndarray
    blocks: list  # (name, kind, P indices, extra)

    @classmethod
    def from_config(cls, cfg: Config) -> "Layout":  # noqa: PLR0912 - one branch per calibrate switch
        """The layout of ``cfg``: the start vector P0 from the config and one block per free parameter."""
        m, c, n = cfg.robot.material, cfg.calibrate, cfg.robot.geometry.n_chambers
        if m.law == "neo_hooke":
            consts = [0.5 * float(m.shear_modulus_mpa or 0.0), 0.0, 0.0, 0.0]
        else:
            consts = [float(getattr(m, k) or 0.0) for k in LAW_KEYS]
        gains = cfg.robot.chamber_gains or (1.0,) * n
        offsets = cfg.robot.chamber_offsets_kpa or (0.0,) * n
        P0 = np.concatenate(
            [
                consts,
                [m.bulk_modulus_mpa, cfg.robot.wrapping.fibre_modulus_mpa],
                gains,
                offsets,
                geometry_vector(cfg.robot.geometry).ravel(),
                np.asarray(c.registration_rotation_deg) * DEG,
                c.registration_translation_mm,
                [c.coil_offset_mm],
            ]
        )
        blocks: list = []
        if c.material:
            for j in _LAW_FREE[m.law]:
                name = "shear_modulus_mpa" if m.law == "neo_hooke" else LAW_KEYS[j]
                blocks.append((name, "log" if P0[j] > 0 else "lin", [j], 0.1 * P0[0]))
        if c.bulk_modulus:
            blocks.append(("bulk_modulus_mpa", "log", [4], None))
        if c.fibre_modulus:
            blocks.append(("fibre_modulus_mpa", "log", [5], None))
        g = list(range(6, 6 + n))
        if c.gains == "absolute":
            blocks += [(f"gain_{k + 1}", "log", [6 + k], None) for k in range(n)]
        elif c.gains == "relative":
            B = contrast_basis(n)
            blocks += [(f"gain_contrast_{j + 1}", "contrast", g, B[:, j]) for j in range(n - 1)]
        if c.pressure_offsets:
            blocks += [(f"offset_{k + 1}_kpa", "lin1", [6 + n + k], None) for k in range(n)]
        g0 = geometry_start(n)
        for key in c.geometry:
            j = GEOM_FREE[key]
            if j == 3:  # angles: N - 1 contrasts (x in deg)
                B = contrast_basis(n)
                idx = [g0 + 4 * k + 3 for k in range(n)]
                blocks += [(f"chamber_angle_contrast_{i + 1}", "geocontrast", idx, B[:, i]) for i in range(n - 1)]
            else:
                blocks += [(f"chamber_{k + 1}_{GEOM_KEYS[j]}", "geo", [g0 + 4 * k + j], None) for k in range(n)]
        r = fem_size(n)
        if c.registration:
            blocks += [(REG_NAMES[i], "deg", [r + i], None) for i in range(3)]
            blocks += [(REG_NAMES[3 + i], "lin1", [r + 3 + i], None) for i in range(3)]
        if c.coil_offset:
            blocks.append(("coil_offset_mm", "lin1", [r + 6], None))
        return cls(m.law, n, P0, blocks)

    # ------------------------------------------------------------------ the map
    @property
    def x_names(self) -> list[str]:
        """Names of the free parameters, in the order of x."""
        return [b[0] for b in self.blocks]

    @property
    def size(self) -> int:
        """Number of free parameters (the length of x)."""
        return len(self.blocks)

    @property
    def n_fem(self) -> int:
        """Length of the FEM part of P (material, gains, offsets, geometry)."""
        return fem_size(self.n)

    @property
    def geometry_slice(self) -> slice:
        """The chamber-geometry entries of P ((N, 4) row-major, GEOM_KEYS)."""
        return slice(geometry_start(self.n), fem_size(self.n))

    def P(self, x: np.ndarray) -> np.ndarray:
        """The physical vector at x."""
        P, logg = self.P0.copy(), np.zeros(self.n)
        for xi, (_, kind, idx, extra) in zip(x, self.blocks):
            j = idx[0]
            if kind == "log":
                P[j] = self.P0[j] * math.exp(xi)
            elif kind == "lin":
                P[j] = self.P0[j] + extra * xi
            elif kind == "deg":
                P[j] = self.P0[j] + xi * DEG
            elif kind in ("lin1", "geo"):
                P[j] = self.P0[j] + xi
            elif kind == "contrast":
                logg += extra * xi
            elif kind == "geocontrast":
                P[idx] += extra * xi
        if any(b[1] == "contrast" for b in self.blocks):
            P[6 : 6 + self.n] = self.P0[6 : 6 + self.n] * np.exp(logg)
        return P

    def dP_dx(self, x: np.ndarray) -> np.ndarray:
        """(len(P), size) exact derivative of :meth:`P`."""
        P = self.P(x)
        D = np.zeros((len(P), self.size))
        for i, (_, kind, idx, extra) in enumerate(self.blocks):
            j = idx[0]
            if kind == "log":
                D[j, i] = P[j]
            elif kind == "lin":
                D[j, i] = extra
            elif kind == "deg":
                D[j, i] = DEG
            elif kind in ("lin1", "geo"):
                D[j, i] = 1.0
            elif kind == "contrast":
                D[6 : 6 + self.n, i] = P[6 : 6 + self.n] * extra
            elif kind == "geocontrast":
                D[idx, i] = extra
        return D

    @property
    def fem_free(self) -> np.ndarray:
        """Indices of the FEM entries of P that some free coordinate moves."""
        D = self.dP_dx(np.zeros(self.size))
        return np.flatnonzero(np.any(D[: self.n_fem] != 0, axis=1))

    # ------------------------------------------------------------------ reporting
    def quantities(self) -> tuple[list[str], np.ndarray]:  # noqa: PLR0912 - one branch per parameter group
        """Reported parameters as a linear map of P: (names, A) with q = A P."""
        names, rows = [], []
        N = len(self.P0)

        def row(entries):
            a = np.zeros(N)
            for j, v in entries:
                a[j] = v
            return a

        kinds = {b[0]: b for b in self.blocks}
        if self.law == "neo_hooke":
            if "shear_modulus_mpa" in kinds:
                names.append("shear_modulus_mpa")
                rows.append(row([(0, 2.0)]))
        else:
            for b in self.blocks:
                if b[0] in LAW_KEYS:
                    names.append(b[0])
                    rows.append(row([(b[2][0], 1.0)]))
            if any(b[0] in LAW_KEYS for b in self.blocks):
                names.append("initial_shear_modulus_mpa")
                rows.append(row([(0, 2.0), (1, 2.0)]))
        for key, j in (("bulk_modulus_mpa", 4), ("fibre_modulus_mpa", 5)):
            if key in kinds:
                names.append(key)
                rows.append(row([(j, 1.0)]))
        if any(b[1] == "contrast" or b[0].startswith("gain_") for b in self.blocks):
            for k in range(self.n):
                names.append(f"gain_{k + 1}")
                rows.append(row([(6 + k, 1.0)]))
        for k in range(self.n):
            if f"offset_{k + 1}_kpa" in kinds:
                names.append(f"offset_{k + 1}_kpa")
                rows.append(row([(6 + self.n + k, 1.0)]))
        gs = self.geometry_slice.start
        for j, key in enumerate(GEOM_KEYS):
            if any(b[1] in ("geo", "geocontrast") and (b[2][0] - gs) % 4 == j for b in self.blocks):
                for k in range(self.n):
                    names.append(f"chamber_{k + 1}_{key}")
                    rows.append(row([(gs + 4 * k + j, 1.0)]))
        r = self.n_fem
        for i, key in enumerate(REG_NAMES):
            if key in kinds:
                names.append(key)
                rows.append(row([(r + i, 1.0 / DEG if i < 3 else 1.0)]))
        return names, np.array(rows).reshape(len(rows), N)

    def apply(self, cfg: Config, P: np.ndarray) -> Config:
        """``cfg`` with the physical vector P written into robot.material, robot.wrapping,
        robot.chamber_gains and the calibrate registration (the plant untouched)."""
        m = cfg.robot.material
        upd: dict = {"bulk_modulus_mpa": float(P[4])}
        if m.law == "neo_hooke":
            upd["shear_modulus_mpa"] = 2.0 * float(P[0])
        else:
            for j, key in enumerate(LAW_KEYS):
                # a coefficient the config sets, or a free one the fit moved off zero
                if getattr(m, key) is not None or (P[j] != 0.0 and j in _LAW_FREE[m.law]):
                    upd[key] = float(P[j])
        robot_upd: dict = {
            "material": m.model_copy(update=upd),
            "wrapping": cfg.robot.wrapping.model_copy(update={"fibre_modulus_mpa": float(P[5])}),
        }
        gains = tuple(float(g) for g in P[6 : 6 + self.n])
        if cfg.robot.chamber_gains is not None or any(g != 1.0 for g in gains):
            robot_upd["chamber_gains"] = gains
        offsets = tuple(float(b) for b in P[6 + self.n : 6 + 2 * self.n])
        if cfg.robot.chamber_offsets_kpa is not None or any(b != 0.0 for b in offsets):
            robot_upd["chamber_offsets_kpa"] = offsets
        G = np.asarray(P[self.geometry_slice], float).reshape(self.n, 4)
        geometry = geometry_with(cfg.robot.geometry, G)
        if geometry != cfg.robot.geometry:
            robot_upd["geometry"] = geometry
        r = self.n_fem
        cal = cfg.calibrate.model_copy(
            update={
                "registration_rotation_deg": tuple(float(v) for v in P[r : r + 3] / DEG),
                "registration_translation_mm": tuple(float(v) for v in P[r + 3 : r + 6]),
                "coil_offset_mm": float(P[r + 6]),
            }
        )
        upd_cfg: dict = {"robot": cfg.robot.model_copy(update=robot_upd), "calibrate": cal}
        if len(set(gains)) > 1 or len(set(offsets)) > 1 or geometry.chambers is not None:
            upd_cfg["sweep"] = cfg.sweep.model_copy(update={"symmetry_copies": False})
        return cfg.model_copy(update=upd_cfg)
