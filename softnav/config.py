"""Typed configuration models for every YAML section.

Every model forbids unknown keys and accepts only finite numbers; units are carried
in field names (``_mm``, ``_kpa``, ``_mpa``, ``_deg``, ``_s``). YAML is parsed once at
the edge (:func:`load_config`) and model objects are passed down, never dicts.
"""

from __future__ import annotations

import copy
import itertools
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    StrictInt,
    StrictStr,
    ValidationError,
    model_serializer,
    model_validator,
)

from softnav.errors import ConfigError

Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Positive = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
PosInt = Annotated[int, Strict(), Field(gt=0)]
Vec3 = tuple[Finite, Finite, Finite]

#: the least bulk-to-shear modulus ratio K / mu0 of ``robot.material``. The volumetric term
#: K/2 (J - 1)^2 with the Q1/P0 mean-dilatation element is the model of a *nearly
#: incompressible* rubber; K / mu0 = 20 is Poisson's ratio nu = (3 K/mu0 - 2) / (6 K/mu0 + 2)
#: = 0.475, the compressibility Abaqus/Explicit assumes for a rubber given as incompressible,
#: and the lowest value commonly still called nearly incompressible. Silicones are ~1e4-1e5
#: (the robots: 500, nu = 0.499); a K at or below mu0 is a unit slip or a swapped key, not a
#: material.
MIN_BULK_TO_SHEAR = 20.0
#: the gap the cavity must leave around the robot at rest, in mm: twice the tracker's
#: position noise (``plant.position_noise_mm`` 0.5 mm) and above the lab's residual
#: registration error (``plant.deviations.registration_translation_mm``, ~0.9 mm): a body
#: closer than this to S may touch it in the lab
REST_CLEARANCE_MM = 1.0
#: joins the problems one validator found; :func:`format_errors` reports each as its own item
PROBLEM_SEP = "\n"


def _refuse(problems: list[str]) -> None:
    """Raise one ValueError carrying every problem found (none: return)."""
    if problems:
        raise ValueError(PROBLEM_SEP.join(problems))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ChamberGeometry(_Model):
    """One chamber's deviation from the nominal chamber of :class:`Geometry` (a fabricated
    part: docs/probe.md "The fabricated robot"). All default 0 (the nominal chamber).

    ``inner_radius_mm`` is added to ``chamber_inner_radius_mm`` (the core pin's radius);
    ``wall_mm`` to the wall thickness ``chamber_outer_radius_mm - chamber_inner_radius_mm``
    (so the outer radius moves by both); ``radial_mm`` to ``pitch_radius_mm`` and
    ``angle_deg`` to the chamber's nominal angle k 360/N (counter-clockwise about +z): the
    chamber centre's position; ``wrap_pitch_mm`` to ``wrapping.wrap_pitch_mm`` of this
    chamber's wrap."""

    inner_radius_mm: Finite = 0.0
    wall_mm: Finite = 0.0
    radial_mm: Finite = 0.0
    angle_deg: Finite = 0.0
    wrap_pitch_mm: Finite = 0.0


class Geometry(_Model):
    """Cross-section and length of the N-chamber actuator (robot frame: base at z=0, axis +z)."""

    n_chambers: Annotated[int, Strict(), Field(ge=2, le=8)] = 3
    outer_radius_mm: Positive
    chamber_inner_radius_mm: Positive
    chamber_outer_radius_mm: Positive
    pitch_radius_mm: Positive
    length_mm: Positive
    tip_cap_mm: Positive
    #: per-chamber deviations from the nominal chamber above (None: all chambers nominal,
    #: the section exactly N-fold symmetric); one entry per chamber (softnav.mesh.build)
    chambers: tuple[ChamberGeometry, ...] | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # unset per-chamber deviations stay out of dumps: existing configs keep their hashes
        d = handler(self)
        if d.get("chambers") is None:
            d.pop("chambers", None)
        return d

    def chamber(self, k: int) -> ChamberGeometry:
        """Chamber ``k``'s deviations (zero when ``chambers`` is unset)."""
        return self.chambers[k] if self.chambers is not None else ChamberGeometry()


class Divisions(_Model):
    """Element divisions. ``chamber_segments`` is the number of element edges around each
    chamber circle and must be a multiple of 8 (four blocks of equal count, the one
    facing the axis with an even count so that the axis is a node)."""

    chamber_segments: PosInt = 8
    wall_layers: PosInt = 1
    web_layers: PosInt = 1
    core_layers: PosInt = 1
    axial_layers: PosInt = 17
    cap_layers: PosInt = 4

    @model_validator(mode="after")
    def _segments(self) -> "Divisions":
        if self.chamber_segments % 8:
            raise ValueError(f"chamber_segments = {self.chamber_segments}: must be a multiple of 8")
        return self


#: the isochoric laws of softnav.fem.solid, and the constants each one takes
MaterialLaw = Literal["neo_hooke", "mooney_rivlin", "yeoh"]
_LAW_CONSTANTS = {
    "neo_hooke": ("shear_modulus_mpa",),
    "mooney_rivlin": ("c10_mpa", "c01_mpa"),
    "yeoh": ("c10_mpa", "c20_mpa", "c30_mpa"),
}


class Material(_Model):
    """Nearly incompressible hyperelastic silicone, psi = W_iso(I1_bar, I2_bar) + K/2 (J - 1)^2
    (softnav.fem.solid; docs/model.md "Material laws"). ``law`` chooses W_iso, in MPa:

    * ``neo_hooke`` (default): mu/2 (I1_bar - 3), mu = ``shear_modulus_mpa`` (= 2 C10);
    * ``mooney_rivlin``: C10 (I1_bar - 3) + C01 (I2_bar - 3), ``c10_mpa`` and ``c01_mpa``;
    * ``yeoh``: C10 x + C20 x^2 + C30 x^3, x = I1_bar - 3, ``c10_mpa`` (``c20_mpa``,
      ``c30_mpa`` default 0).

    A law takes only its own keys (``shear_modulus_mpa`` is refused for mooney_rivlin and
    yeoh: their initial shear modulus follows from the constants). The initial shear
    modulus mu0 = 2 (C10 + C01) (``initial_shear_modulus_mpa``; Yeoh 2 C10) must be > 0.
    ``bulk_modulus_mpa`` is K of the volumetric part for every law, in MPa; K / mu0 sets
    the compressibility (500, nu = 0.499, for the robots: keep K = 500 mu0 when switching
    law) and must be at least ``MIN_BULK_TO_SHEAR`` (20) mu0. Stability, not enforced
    beyond mu0 > 0: Mooney-Rivlin is stable for all deformations if C10 >= 0 and
    C01 >= 0; Yeoh as long as dpsi/dI1_bar = C10 + 2 C20 x + 3 C30 x^2 > 0, i.e.
    everywhere if C20, C30 >= 0 (or C30 > 0 and C20^2 < 3 C10 C30),
    otherwise up to the first root x* (``yeoh_stable_limit``)."""

    law: MaterialLaw = "neo_hooke"
    shear_modulus_mpa: Positive | None = None
    c10_mpa: Finite | None = None
    c01_mpa: Finite | None = None
    c20_mpa: Finite | None = None
    c30_mpa: Finite | None = None
    bulk_modulus_mpa: Positive
    density_kg_m3: NonNeg = 1070.0

    @model_validator(mode="after")
    def _law_constants(self) -> "Material":
        own = _LAW_CONSTANTS[self.law]
        for key in ("shear_modulus_mpa", "c10_mpa", "c01_mpa", "c20_mpa", "c30_mpa"):
            if getattr(self, key) is not None and key not in own:
                raise ValueError(
                    f"{key} = {getattr(self, key)}: not a constant of law '{self.law}' (it takes {', '.join(own)})"
                )
        for key in own[:1] if self.law != "mooney_rivlin" else own:
            if getattr(self, key) is None:
                raise ValueError(f"law '{self.law}' needs {key}")
        mu0 = self.initial_shear_modulus_mpa
        if not mu0 > 0:
            raise ValueError(f"law '{self.law}': initial shear modulus 2 (C10 + C01) = {mu0:.6g} MPa must be > 0")
        if self.bulk_modulus_mpa < MIN_BULK_TO_SHEAR * mu0:
            raise ValueError(
                f"bulk_modulus_mpa = {self.bulk_modulus_mpa}: K / mu0 = {self.bulk_modulus_mpa / mu0:.3g} with the "
                f"initial shear modulus mu0 = {mu0:.6g} MPa; a nearly incompressible rubber needs "
                f"K >= {MIN_BULK_TO_SHEAR:g} mu0 = {MIN_BULK_TO_SHEAR * mu0:.6g} MPa (the robots: 500 mu0)"
            )
        return self

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # the default law and unset constants stay out of dumps, so that an existing
        # neo-Hooke config keeps its section hashes (stage caches, committed results)
        d = handler(self)
        return {k: v for k, v in d.items() if v is not None and not (k == "law" and v == "neo_hooke")}

    @property
    def initial_shear_modulus_mpa(self) -> float:
        """mu0 = 2 (C10 + C01) in MPa (neo_hooke: ``shear_modulus_mpa``)."""
        if self.law == "neo_hooke":
            return float(self.shear_modulus_mpa or 0.0)
        return 2.0 * (float(self.c10_mpa or 0.0) + float(self.c01_mpa or 0.0))

    @property
    def yeoh_stable_limit(self) -> float:
        """Yeoh: the first x = I1_bar - 3 > 0 where dpsi/dI1_bar reaches 0 (inf if never;
        inf for the other laws, whose first derivatives are constant)."""
        if self.law != "yeoh":
            return math.inf
        c1, c2, c3 = float(self.c10_mpa or 0.0), float(self.c20_mpa or 0.0), float(self.c30_mpa or 0.0)
        a, b = 3.0 * c3, 2.0 * c2  # a x^2 + b x + c1 = 0
        if a == 0.0:
            return -c1 / b if b < 0 else math.inf
        disc = b * b - 4.0 * a * c1
        if disc < 0:
            return math.inf
        roots = [x for x in ((-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)) if x > 0]
        return min(roots) if roots else math.inf

    def with_shear_scale(self, factor: float) -> "Material":
        """A copy with every isochoric constant (mu, or C10, C01, C20, C30) scaled by
        ``factor`` and K unchanged: a stiffer or softer silicone of the same law (the
        plant's model mismatch)."""
        keys = [k for k in _LAW_CONSTANTS[self.law] if getattr(self, k) is not None]
        return self.model_copy(update={k: getattr(self, k) * factor for k in keys})


class Wrapping(_Model):
    """Kevlar strain wrapping, one helix around each chamber at its outer radius."""

    fibre_modulus_mpa: Positive = 70_000.0
    fibre_diameter_mm: Positive = 0.25
    wrap_pitch_mm: Positive = 1.0


class Robot(_Model):
    """The robot: geometry, mesh divisions, material, wrapping and pressure limit (kPa)."""

    geometry: Geometry
    divisions: Divisions = Divisions()
    material: Material
    wrapping: Wrapping = Wrapping()
    u_max_kpa: Positive
    min_wall_mm: Positive = 0.5
    #: per-chamber effective pressure gains g_k (chamber k is loaded by g_k times its
    #: pressure; None: all 1), as fitted by ``softnav calibrate`` (docs/calibration.md)
    chamber_gains: tuple[Positive, ...] | None = None
    #: per-chamber pressure offsets b_k in kPa (chamber k is loaded by g_k (p_k - b_k);
    #: None: all 0), as fitted by ``softnav calibrate`` (a pressure sensor's zero error)
    chamber_offsets_kpa: tuple[Finite, ...] | None = None

    @model_validator(mode="after")
    def _geometry(self) -> "Robot":
        problems = geometry_problems(self.geometry, self.min_wall_mm)
        for k, c in enumerate(self.geometry.chambers or ()):
            if self.wrapping.wrap_pitch_mm + c.wrap_pitch_mm <= 0:
                problems.append(
                    f"geometry.chambers.{k}.wrap_pitch_mm = {c.wrap_pitch_mm}: chamber {k}'s wrap pitch "
                    f"{self.wrapping.wrap_pitch_mm + c.wrap_pitch_mm:.3g} mm must be > 0"
                )
        for key in ("chamber_gains", "chamber_offsets_kpa"):
            v = getattr(self, key)
            if v is not None and len(v) != self.geometry.n_chambers:
                problems.append(
                    f"{key} = {list(v)}: need one value per chamber (geometry.n_chambers = {self.geometry.n_chambers})"
                )
        _refuse(problems)
        return self

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # unset chamber gains stay out of dumps: existing configs keep their section hashes
        d = handler(self)
        for key in ("chamber_gains", "chamber_offsets_kpa"):
            if d.get(key) is None:
                d.pop(key, None)
        return d


def geometry_problems(g: Geometry, min_wall_mm: float) -> list[str]:
    """Why the cross-section cannot be built, one line per problem naming key and value
    (empty: it can)."""
    ri, ro, rp, R = (
        g.chamber_inner_radius_mm,
        g.chamber_outer_radius_mm,
        g.pitch_radius_mm,
        g.outer_radius_mm,
    )
    problems = []
    if ri >= ro:
        problems.append(f"geometry.chamber_inner_radius_mm = {ri}: must be below chamber_outer_radius_mm = {ro}")
    elif ro - ri < min_wall_mm:
        problems.append(
            f"geometry.chamber_outer_radius_mm = {ro}: chamber wall {ro - ri:.3g} mm thinner than "
            f"min_wall_mm = {min_wall_mm}"
        )
    skin = R - (rp + ro)
    if skin < min_wall_mm:
        problems.append(
            f"geometry.outer_radius_mm = {R}: chamber crosses or nearly touches the outer wall "
            f"(skin {skin:.3g} mm, pitch_radius_mm + chamber_outer_radius_mm = {rp + ro}, min_wall_mm = {min_wall_mm})"
        )
    core = rp - ro
    if core < min_wall_mm:
        problems.append(
            f"geometry.pitch_radius_mm = {rp}: chambers reach the axis "
            f"(core web {core:.3g} mm < min_wall_mm = {min_wall_mm})"
        )
    gap = 2 * rp * math.sin(math.pi / g.n_chambers) - 2 * ro
    if gap < min_wall_mm:
        problems.append(
            f"geometry.pitch_radius_mm = {rp}: neighbouring chambers overlap or touch "
            f"(gap {gap:.3g} mm < min_wall_mm = {min_wall_mm})"
        )
    if g.tip_cap_mm >= g.length_mm:
        problems.append(f"geometry.tip_cap_mm = {g.tip_cap_mm}: must be shorter than length_mm = {g.length_mm}")
    if g.tip_cap_mm < min_wall_mm:
        problems.append(f"geometry.tip_cap_mm = {g.tip_cap_mm}: thinner than min_wall_mm = {min_wall_mm}")
    if g.chambers is not None and not problems:
        problems += chamber_problems(g, min_wall_mm)
    return problems


def chamber_layout(g: Geometry, k: int) -> tuple[float, float, float, float]:
    """Chamber ``k``'s (inner radius, outer radius, pitch radius, angle in rad) with its
    deviations (:class:`ChamberGeometry`) applied."""
    c = g.chamber(k)
    ri = g.chamber_inner_radius_mm + c.inner_radius_mm
    ro = ri + (g.chamber_outer_radius_mm - g.chamber_inner_radius_mm) + c.wall_mm
    return ri, ro, g.pitch_radius_mm + c.radial_mm, 2 * math.pi * k / g.n_chambers + math.radians(c.angle_deg)


def chamber_problems(g: Geometry, min_wall_mm: float) -> list[str]:
    """Per-chamber rules of ``geometry.chambers``: one entry per chamber, and each deviated
    chamber keeps the walls of :func:`geometry_problems` and stays inside its own mesh sector
    (the radial lines half-way to its neighbours, where the sectors of softnav.mesh.build meet)."""
    n = g.n_chambers
    if g.chambers is None or len(g.chambers) != n:
        return [f"geometry.chambers: {len(g.chambers or ())} entries, need one per chamber ({n})"]
    beta = math.pi / n
    problems = []
    for k in range(n):
        ri, ro, rp, _ang = chamber_layout(g, k)
        key = f"geometry.chambers.{k}"
        if ri <= 0:
            problems.append(f"{key}.inner_radius_mm: chamber inner radius {ri:.3g} mm must be > 0")
        if ro - ri < min_wall_mm:
            problems.append(f"{key}.wall_mm: chamber wall {ro - ri:.3g} mm thinner than min_wall_mm = {min_wall_mm}")
        if g.outer_radius_mm - (rp + ro) < min_wall_mm:
            skin = g.outer_radius_mm - rp - ro
            problems.append(f"{key}.radial_mm: skin {skin:.3g} mm < min_wall_mm = {min_wall_mm}")
        if rp - ro < min_wall_mm:
            problems.append(f"{key}.radial_mm: core web {rp - ro:.3g} mm < min_wall_mm = {min_wall_mm}")
        off = abs(math.radians(g.chambers[k].angle_deg))
        margin = rp * math.sin(beta - off) - ro if off < beta else -math.inf
        if margin < min_wall_mm / 2:
            problems.append(
                f"{key}.angle_deg: chamber {k} leaves its sector (clearance {margin:.3g} mm to the sector "
                f"boundary, need min_wall_mm / 2 = {min_wall_mm / 2})"
            )
    return problems


def sphere_rest_distance_mm(center_mm: tuple[float, float, float], g: Geometry) -> float:
    """The largest distance (mm) from ``center_mm`` of a point of the robot at rest: the
    cylinder of radius ``outer_radius_mm`` about the z axis from the base (z = 0) to the tip
    (z = ``length_mm``). The farthest point is on a rim, on the side away from the centre."""
    cx, cy, cz = center_mm
    return math.hypot(math.hypot(cx, cy) + g.outer_radius_mm, max(abs(cz), abs(g.length_mm - cz)))


class Solver(_Model):
    """Newton-Raphson with load increments and cut-back (see softnav.fem.solve)."""

    gravity_direction: Vec3 = (0.0, 0.0, -1.0)  # robot frame: base at the bottom, pointing up
    gravity_m_s2: NonNeg = 9.81
    increments: PosInt = 8
    max_increments: PosInt = 256
    max_newton: PosInt = 25
    # Convergence (softnav.fem.solve.Newton): at the state u_n, |r| < tol_force * max(1,
    # |f_ext| * 1e3) N and the Newton correction |du_n| < tol_displacement_mm (norm over
    # all 4629 dofs of the paper mesh); du_n is then applied, so the remaining error is
    # ~C |du_n|^2. Measured on the paper grid: corrections of 1.35e-3 and 2.15e-3 mm were
    # followed by 1.3e-6 and 3.9e-6 mm (C ~ 0.8 /mm; up to ~5 /mm from rest), so 3e-3 mm
    # leaves <= ~5e-5 mm, a two-hundredth of the 0.01 mm the lookup table needs.
    tol_force: Positive = 1e-6
    tol_displacement_mm: Positive = 3e-3

    @model_validator(mode="after")
    def _solver(self) -> "Solver":
        problems: list[str] = []
        if self.gravity_m_s2 > 0 and not any(self.gravity_direction):
            problems.append("gravity_direction = [0, 0, 0]: needs a non-zero direction (or gravity_m_s2: 0)")
        if self.increments > self.max_increments:
            problems.append(f"increments = {self.increments}: above max_increments = {self.max_increments}")
        _refuse(problems)
        return self


class Sweep(_Model):
    """The pressure grid: ``chambers`` are swept over ``points_per_axis`` values each from 0
    to ``upper_kpa`` (default u_max) in equal steps, or an explicit list of ``levels_kpa``.
    ``symmetry_copies``: the dihedral symmetry of the cross-section does the rest: only the
    triangle p_c1 <= p_c0 of the grid is solved, the other half is its mirror image (across
    the plane bisecting the swept chambers), and rotations by 360/N deg fill the other
    chambers; the sweep checks the mesh is symmetric, node by node, and refuses otherwise
    (set it false for a robot with unequal chambers)."""

    chambers: tuple[StrictInt, ...] = (0, 1)
    points_per_axis: Annotated[int, Strict(), Field(ge=2)] = 31
    upper_kpa: Positive | None = None
    levels_kpa: tuple[NonNeg, ...] | None = None
    store_displacements: StrictBool = False
    symmetry_copies: StrictBool = True
    #: a pressure added to every chamber at every grid point (kPa): the grid spans
    #: c 1 + [0, upper]^2 on the swept chambers; the simulated robot's truth sweep solves
    #: such layers (``plant.common_levels``) to cover states with every chamber pressurised
    common_kpa: NonNeg = 0.0
    #: the controller's model solved on common-mode layers too (every chamber pressurised),
    #: as the simulated robot's truth sweep is (``plant.common_levels``, the same layers:
    #: softnav.plant.deviations.common_layers); the open-loop feedforward interpolates
    #: between them (softnav.control.openloop). None: the two-chamber grids only, and such
    #: states come from the first-order common-mode rule, measured 1.98 mm RMS (pointing)
    #: off the ci pipeline's calibrated model at its open-loop commands, 0.58 mm with 5
    #: levels (docs/calibration.md, "The open-loop floor")
    common_levels: Annotated[int, Strict(), Field(ge=2)] | None = None
    #: held-out pressures every sweep solves besides its grid (uniform random points on its
    #: face, drawn with ``holdout_seed``): the table's interpolation error there (max and RMS,
    #: position mm and axis deg) is stored in sweep.h5 and printed by ``softnav report``
    #: (softnav.sweep.holdout); 0 solves none
    holdout_points: Annotated[int, Strict(), Field(ge=0, le=1000)] = 12
    holdout_seed: StrictInt = 0

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # an unset common pressure or layer count stays out of dumps: existing configs keep their hashes
        d = handler(self)
        if not d.get("common_kpa"):
            d.pop("common_kpa", None)
        if d.get("common_levels") is None:
            d.pop("common_levels", None)
        return d


class Lookup(_Model):
    """The table the controller searches (softnav.stages.lookup): ``points_per_axis`` targets
    per swept chamber and face, resampled from the sweep's interpolant (the bicubic Hermite
    of its samples and exact sensitivities, softnav.lookup.interp), so that the FEM grid
    (``sweep.points_per_axis``) is what accuracy needs and the lookup's density what the
    controller's FOV needs (the paper's 31 x 31). None: the sweep's own samples."""

    points_per_axis: Annotated[int, Strict(), Field(ge=2, le=257)] | None = None


class Cavity(_Model):
    """The cavity surface S in the robot base frame (mm): a sphere (the paper: 30 cm
    diameter) or a closed triangle mesh file (STL/OBJ/PLY, relative paths are relative
    to the config file). It must hold the robot at rest (the cylinder of
    ``outer_radius_mm`` from z = 0 to ``length_mm``) with ``REST_CLEARANCE_MM`` around it:
    a sphere is checked by :class:`Config`, a mesh where its file is read
    (softnav.stages.lookup.check_holds_robot)."""

    shape: Literal["sphere", "mesh"] = "sphere"
    diameter_mm: Positive = 300.0
    center_mm: Vec3 = (0.0, 0.0, 100.0)
    mesh_file: StrictStr | None = None

    @model_validator(mode="after")
    def _mesh(self) -> "Cavity":
        if self.shape == "mesh" and not self.mesh_file:
            raise ValueError("cavity.shape = 'mesh' needs cavity.mesh_file")
        return self


#: how the controller gets its Jacobian (softnav.control.controller)
#: "fitted": the paper's eq. 5 on the FOV neighbours; "analytic": the sweep's exact
#: sensitivities interpolated at the current pressures; "fem_async": the full FEM solved in a
#: background process at the current pressures (softnav.control.async_fem), the table's
#: sensitivities until its first result; "online": the reduced model of the controller's
#: sweep (rom.h5) solved at every control step at the current pressures, warm-started from
#: the previous step, its exact tip sensitivities (softnav.control.online)
JacobianMode = Literal["fitted", "analytic", "fem_async", "online"]
#: the simulated robot's kinematics (softnav.plant): "table" the Hermite interpolant of its truth
#: sweep (FemPlant), "rom" its own reduced model solved at every new pressure state (RomPlant)
PlantModel = Literal["table", "rom"]


class Controller(_Model):
    """Kinematic FOV neighbours, Jacobian and QP inverse kinematics (softnav.control);
    field meanings in softnav.control.controller.ControllerParams, which is built from
    this section by :func:`softnav.control.controller.controller_params` (the only place).
    Rules: ``fov_half_angle_deg <= fov_max_deg < 90``; ``h_min`` above the chamber count."""

    fov_half_angle_deg: Positive = 10.0
    fov_widen_factor: Annotated[float, Strict(), Field(ge=1.0, allow_inf_nan=False)] = 1.5
    fov_max_deg: Annotated[float, Strict(), Field(gt=0, lt=90, allow_inf_nan=False)] = 30.0
    h_min: PosInt | None = None
    pressure_radius_kpa: Positive | None = None
    qp_lambda: Positive = 1.0
    qp_w: NonNeg = 0.1
    du_max_kpa: Positive | None = 5.0
    gain: Positive = 0.5
    step_cap: Positive = 0.05
    jacobian: JacobianMode = "fitted"
    sensitivity_k: PosInt = 4
    # jacobian: online in real time: the longest a control step waits for the reduced solve
    # at its own pressures (the solve runs in a process of its own; past the deadline the
    # step takes the newest finished sensitivities; softnav.control.online). None: half the
    # control period (25 ms at 20 Hz; the paper robot's warm local step is ~16 ms, a box
    # entered for the first time 50-250 ms). Fake-clock runs solve every step in the loop.
    online_budget_s: NonNeg | None = None
    # reference feedforward: dy = dy_ref + gain * e (dy_ref: the reference's own motion over
    # the next step in the camera image) instead of the paper's dy = gain * (e + dy_ref),
    # which trails the path by v (1 - g) / g; measured in docs/controller.md
    feedforward: StrictBool = True
    # the tip force estimated at every step from the tracker's pose against the model's at
    # the measured pressures, through the table's tip compliance (softnav.control.load_estimate):
    # logged, and the monitor's forward map is the pose under it. Needs a table whose sweep
    # stored the compliance (dpos_df, daxis_df)
    load_estimation: StrictBool = False
    # with load_estimation: the host stops safe (status contact_force, vented) when a detected
    # contact's estimated force exceeds this (N). 0.4 N: the mean of the average forces
    # surgeons apply to the most delicate tissue class, nervous tissue (Golahmadi, Khan,
    # Mylonas & Marcus, "Tool-tissue forces in surgery: a systematic review", Annals of
    # Medicine and Surgery 65, 2021, PMC8058906)
    max_contact_force_n: Positive = 0.4

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # the online budget stays out of dumps of the other Jacobians: existing hashes hold
        d = handler(self)
        if self.jacobian != "online":
            d.pop("online_budget_s", None)
        if not self.load_estimation:  # unset, they stay out of dumps: existing hashes hold
            d.pop("load_estimation", None)
            d.pop("max_contact_force_n", None)
        return d

    @model_validator(mode="after")
    def _fov(self) -> "Controller":
        if self.fov_half_angle_deg > self.fov_max_deg:
            raise ValueError(
                f"fov_half_angle_deg = {self.fov_half_angle_deg}: above fov_max_deg = {self.fov_max_deg} "
                "(need fov_half_angle_deg <= fov_max_deg < 90)"
            )
        return self


class Trajectory(_Model):
    """Target path on S: the paper's figure-eight, a helix, or a CSV polyline (mm)."""

    kind: Literal["figure_eight", "helix", "csv"] = "figure_eight"
    center_direction: Vec3 = (0.0, 0.0, 1.0)
    size_deg: Positive | None = 40.0
    size_mm: Positive | None = None
    shape: Literal["gerono", "bernoulli"] = "gerono"
    points_per_loop: PosInt = 400
    loops: PosInt = 2
    helix_start_deg: NonNeg = 5.0
    helix_end_deg: Positive = 35.0
    helix_turns: Positive = 3.0
    csv_file: StrictStr | None = None
    spacing_mm: Positive = 2.0

    @model_validator(mode="after")
    def _kind(self) -> "Trajectory":
        problems: list[str] = []
        if not any(self.center_direction):
            problems.append("center_direction = [0, 0, 0]: needs a non-zero direction")
        if self.kind == "figure_eight" and self.size_deg is None and self.size_mm is None:
            problems.append("kind = 'figure_eight' needs size_deg or size_mm")
        if self.kind == "figure_eight" and self.size_deg is not None and self.size_deg >= 180:
            problems.append(f"size_deg = {self.size_deg}: must be below 180")
        if self.helix_end_deg <= self.helix_start_deg:
            problems.append(
                f"helix_end_deg = {self.helix_end_deg}: must exceed helix_start_deg = {self.helix_start_deg}"
            )
        if self.helix_end_deg >= 90:
            problems.append(f"helix_end_deg = {self.helix_end_deg}: must be below 90")
        if self.kind == "csv" and not self.csv_file:
            problems.append("kind = 'csv' needs trajectory.csv_file")
        _refuse(problems)
        return self


class RigDeviations(_Model):
    """How the simulated rig differs from an ideal one, besides the robot body itself
    (``plant.robot``). Documented with the sources of the magnitudes in docs/probe.md
    ("The fabricated robot"); applied by softnav.plant.deviations.

    Fabrication, drawn per chamber from N(0, sd) with ``seed`` and added to
    ``plant.robot.geometry.chambers``: ``chamber_radius_sd_mm`` (core pin radius),
    ``wall_sd_mm`` (wall thickness), ``chamber_position_sd_mm`` (chamber centre, radial and
    tangential each), ``wrap_pitch_sd_mm``. Mounting: the robot's base is rotated by the
    rotation vector ``mount_tilt_deg`` (x, y, z; gravity then acts on the body in a tilted
    direction) and shifted by ``mount_offset_mm`` relative to the frame the host (and the
    cavity) uses. EM tracker: readings are in the tracker's frame, ``p_T = R p_B + t`` with
    R the rotation vector ``registration_rotation_deg`` and t ``registration_translation_mm``
    (the residual error of the lab's registration), of the sensor coil, which sits
    ``coil_offset_mm`` beyond the tip face along the tip axis. Pump side: per chamber a
    pressure sensor gain 1 + N(0, ``sensor_gain_sd``) and offset N(0, ``sensor_offset_sd_kpa``)
    (drawn with ``seed``); line compliance: tubing walls ``tubing_compliance_mm3_per_kpa``
    and a trapped air bubble of ``trapped_air_mm3`` at atmospheric pressure (isothermal)."""

    seed: StrictInt = 0
    chamber_radius_sd_mm: NonNeg = 0.1
    wall_sd_mm: NonNeg = 0.1
    chamber_position_sd_mm: NonNeg = 0.15
    wrap_pitch_sd_mm: NonNeg = 0.05
    mount_tilt_deg: Vec3 = (0.4, -0.3, 0.2)
    mount_offset_mm: Vec3 = (0.3, -0.2, 0.1)
    registration_rotation_deg: Vec3 = (0.3, 0.2, -0.4)
    registration_translation_mm: Vec3 = (0.6, -0.5, 0.4)
    coil_offset_mm: Finite = 2.0
    sensor_gain_sd: Annotated[float, Strict(), Field(ge=0, lt=0.2, allow_inf_nan=False)] = 0.015
    sensor_offset_sd_kpa: NonNeg = 0.5
    tubing_compliance_mm3_per_kpa: NonNeg = 0.2
    trapped_air_mm3: NonNeg = 10.0
    atmosphere_kpa: Positive = 101.325


class TipLoad(_Model):
    """A force on the simulated robot's tip face (N, robot base frame), applied from
    ``start_s`` (s after the start of the run) on, through the tip compliance of its truth
    sweep (softnav.plant.loads), or in its own FEM model with ``plant.contact``.
    ``mass_g``: a payload on the tip, its weight ``mass_g * g`` along the plant's gravity
    (solver.gravity_direction), added to ``force_n``."""

    force_n: Vec3 = (0.0, 0.0, 0.0)
    mass_g: NonNeg = 0.0
    start_s: NonNeg = 0.0

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        d = handler(self)
        if self.mass_g == 0:  # unset, it stays out of dumps: existing hashes hold
            d.pop("mass_g", None)
        return d


class Plant(_Model):
    """The simulated robot: its own robot parameters (model mismatch against the
    controller's model), hysteresis, pump dynamics and EM tracker noise. All seeded.

    The truth sweep is run for ``softnav.plant.fem_plant.plant_config(cfg)``: the robot with
    its shear modulus scaled by ``shear_modulus_scale`` and, if set, ``points_per_axis``
    grid points per chamber. ``hysteresis_kpa`` is the full width of the play band between
    chamber pressure and body pose; noise values are standard deviations (RMS for the
    tracker: 3-D position error and axis angle).

    Device-side safety of the pump (docs/protocol.md): ``slew_kpa_s`` is the slew limit of
    the pressure target (default 250 kPa/s: 2.3x the fastest command of the ci closed loop,
    107 kPa/s in results/reference/ci/track.h5, and 0 -> 55 kPa in 0.22 s);
    ``pv_tolerance_kpa`` is how far a reading may sit from the pressure the piston volume
    implies before SENSOR_PV latches (default 5 kPa: 100 x the sensor noise, about 9 % of
    u_max); ``tracker_timeout_s`` closes a tracker session with no request for that long.
    ``sensor_tolerance_kpa`` is the pump's pressure sensors' stated tolerance (a datasheet's
    total error band: ``|reading - true| <= it`` over [0, u_max]); the pump and the host hold
    the sensor-read pressure at most ``robot.u_max_kpa - sensor_tolerance_kpa``
    (:func:`pressure_ceiling_kpa`), so that the true pressure stays <= u_max. None: 0, an
    ideal sensor. The simulated pump refuses sensor errors (``deviations``) beyond it.

    ``model`` (docs/rom.md): ``table`` interpolates the truth sweep (FemPlant); ``rom`` solves
    the plant's own reduced model (the ``truth_rom`` stage: ``softnav rom`` of the plant's
    config on its truth sweep, which must then store displacements) whenever the body
    pressures moved by more than ``rom_tolerance_kpa`` (any chamber) since the last solve,
    warm-started from it (softnav.plant.rom_plant)."""

    shear_modulus_scale: Positive = 1.1
    points_per_axis: Annotated[int, Strict(), Field(ge=2)] | None = None
    hysteresis_kpa: NonNeg = 0.5
    watchdog_s: Positive = 0.2
    trip_factor: Positive = 1.1
    max_piston_rate_mm3_s: Positive = 500.0
    sensor_noise_kpa: NonNeg = 0.05
    slew_kpa_s: Positive = 250.0
    pv_tolerance_kpa: Positive = 5.0
    sensor_tolerance_kpa: NonNeg | None = None
    tracker_timeout_s: Positive = 1.0
    position_noise_mm: NonNeg = 0.5
    axis_noise_deg: NonNeg = 0.3
    seed: StrictInt = 0
    # the simulated robot in absolute terms (docs/probe.md): its own robot section (geometry,
    # per-chamber deviations, material law and constants, wrapping), independent of the
    # controller's ``robot:`` (which calibration changes); None: the old plant, ``robot:``
    # with ``shear_modulus_scale``. ``deviations``: the rig's fabrication, mounting,
    # tracker and pump-side errors (None: an ideal rig)
    robot: Robot | None = None
    deviations: RigDeviations | None = None
    #: the truth sweep's common-mode layers (softnav.plant.fem_plant, docs/probe.md): None
    #: solves the two-chamber grids only, and a state with every chamber pressurised is
    #: reached from its residual by the first-order common-mode rule (measured on the ci
    #: robot: up to 4.5 mm and 8 deg off a direct FEM solve at random pressures); L solves
    #: every sector at the L - 1 common pressures u_max j / (L - 1), j < L - 1, too, and the
    #: plant interpolates between them (cubic Hermite with the FEM sensitivities)
    common_levels: Annotated[int, Strict(), Field(ge=2)] | None = None
    model: PlantModel = "table"
    # 0.05 kPa: the pump's sensor noise (sensor_noise_kpa); a pose error of ~0.1 mm at the
    # paper robot's largest sensitivity (~2 mm/kPa)
    rom_tolerance_kpa: NonNeg = 0.05
    # a force on the tip (None: none)
    tip_load: TipLoad | None = None
    # the simulated robot in contact with the cavity wall: its own full FEM model (the plant
    # config's robot, cavity.* as the wall, tip_load as a force on the tip face) solved at
    # every new pressure state on the fake clock (softnav.plant.contact_plant); the track log
    # gets its true tip and wall forces
    contact: StrictBool = False

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # unset new keys stay out of dumps: existing configs keep their section hashes
        d = handler(self)
        for key in ("robot", "deviations", "common_levels", "sensor_tolerance_kpa", "tip_load"):
            if d.get(key) is None:
                d.pop(key, None)
        if not self.contact:
            d.pop("contact", None)
        if self.model == "table":
            d.pop("model", None)
            d.pop("rom_tolerance_kpa", None)
        if self.robot is not None:  # a factor on the model: meaningless (and refused) then
            d.pop("shear_modulus_scale", None)
        return d

    @model_validator(mode="after")
    def _absolute(self) -> "Plant":
        problems: list[str] = []
        if self.deviations is not None and self.robot is None:
            problems.append("deviations: the rig's deviations need the absolute simulated robot plant.robot")
        if self.contact and self.model != "table":
            problems.append(f"contact: true: the contact plant solves the full FEM (drop model = {self.model!r})")
        if self.contact and self.deviations is not None:
            problems.append("contact: true: the wall is placed in the robot's base frame; drop plant.deviations")
        if self.robot is not None and "shear_modulus_scale" in self.model_fields_set:
            problems.append(
                f"shear_modulus_scale = {self.shear_modulus_scale}: a factor on the model's robot; "
                "with plant.robot the simulated robot is given in absolute terms (drop one)"
            )
        _refuse(problems)
        return self


class Track(_Model):
    """The closed loop: rate, duration and link retry policy. Keep
    ``timeout_s * (1 + retries)`` below ``plant.watchdog_s`` so that a retried setpoint
    still arrives before the device's watchdog vents."""

    rate_hz: Positive = 20.0
    max_steps: PosInt | None = None
    retries: Annotated[int, Strict(), Field(ge=0)] = 3
    timeout_s: Positive = 0.04
    realtime: StrictBool = True
    # tracker-pose filter (softnav.control.pose_filter): model-predicted pose from the measured
    # chamber pressures through the table's sensitivities, corrected by pose_filter_gain of the
    # innovation per reading (1: no filtering); measured in docs/track.md
    pose_filter: Literal["none", "complementary"] = "complementary"
    pose_filter_gain: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] = 0.7
    # approach phase: a path starting farther than approach_tolerance_mm from the first
    # pointing is reached by a lead-in at the path's own speed, then approach_settle_steps
    # steps on its first point; those steps are logged as status "approach", kept out of the
    # statistics
    approach_tolerance_mm: NonNeg = 2.0
    approach_settle_steps: Annotated[int, Strict(), Field(ge=0)] = 5
    # host-side pose checks (safe stop): no new tracker timestamp for stale_periods periods;
    # a tip moving faster than max_tip_speed_mm_s (plus jump_margin_mm of sensor noise) or an
    # axis turning faster than max_axis_rate_deg_s (plus jump_margin_deg) between readings
    stale_periods: PosInt = 3
    max_tip_speed_mm_s: Positive = 400.0
    max_axis_rate_deg_s: Positive = 600.0
    jump_margin_mm: NonNeg = 5.0
    jump_margin_deg: NonNeg = 3.0
    # the tracker checked against the model (softnav.control.monitor, docs/track.md "The
    # tracker against the model"): tracker_noise_mm is the tracker's measured per-reading
    # position noise (RMS of the 3-D error; stated well above the real noise, the frozen-value
    # test fires at rest; 0: no frozen-value test); model_error_mm the RMS
    # of the model's tip-position prediction (softnav calibrate writes its held-out value
    # to calibrated.yaml; the default is a bound for an uncalibrated model);
    # model_motion_error the relative error of the model's predicted motion. A reading's
    # innovation (reading - model at the measured pressures) beyond innovation_gate x its
    # RMS, a change of the innovation over innovation_window_s beyond innovation_gate x the
    # noise plus model_motion_error x the predicted motion, frozen_readings readings whose
    # spread is below the stated noise, or a tracker clock that runs apart from the host's
    # by more than clock_tolerance_s stop the run (exit 3)
    tracker_noise_mm: NonNeg = 0.5
    model_error_mm: Positive = 5.0
    model_motion_error: Annotated[float, Strict(), Field(ge=0, lt=1, allow_inf_nan=False)] = 0.25
    innovation_gate: Annotated[float, Strict(), Field(ge=3, allow_inf_nan=False)] = 4.0
    innovation_window_s: Positive = 0.5
    frozen_readings: Annotated[int, Strict(), Field(ge=3)] = 10
    clock_tolerance_s: Positive = 0.25
    # tracking-error supervisor: the measured pointing error above max_error_mm (or no
    # pointing) for max_error_s stops the run (status tracking_error, exit 3)
    max_error_mm: Positive = 25.0
    max_error_s: Positive = 1.0


class Tracker(_Model):
    """Where the tip pose comes from (docs/lab.md; the address is a runtime flag,
    ``--tracker``).

    ``source``: ``rig`` the simulated tracker on the device link (softnav's protocol at the
    tracker address of the pump's line, docs/protocol.md); ``igtl`` the TRANSFORM messages
    named ``device_name`` of an OpenIGTLink server (PLUS Server, or ``softnav pump-sim
    --igtl-port``), ``--tracker igtl://HOST:PORT``; ``ndi`` an NDI tracker through
    scikit-surgerynditracker, ``--tracker ndi://SERIAL_PORT``: ``ndi_type`` (aurora: the
    wired EM sensors found on the ports; polaris: the tools of ``ndi_tool_files``, ROM
    files), the tool ``ndi_tool`` (the index among the tracker's port handles) is the tip
    sensor, and a frame whose RMS fit error (the tracker's quality value, mm) exceeds
    ``ndi_max_error_mm`` is refused like a missing tool (docs/lab.md "Tracker readings").
    """

    source: Literal["rig", "igtl", "ndi"] = "rig"
    # OpenIGTLink device names are at most 20 bytes of ASCII (the message header's field)
    device_name: Annotated[str, Strict(), Field(min_length=1, max_length=20, pattern=r"^[\x21-\x7e]+$")] = (
        "TipToTracker"
    )
    ndi_type: Literal["aurora", "polaris"] = "aurora"
    ndi_tool_files: tuple[StrictStr, ...] = ()
    ndi_tool: Annotated[int, Strict(), Field(ge=0)] = 0
    ndi_max_error_mm: Positive = 1.0

    @model_validator(mode="after")
    def _tools(self) -> "Tracker":
        if self.ndi_type == "polaris" and not self.ndi_tool_files:
            raise ValueError("ndi_tool_files: a polaris tracks the tools of its ROM files; list at least one")
        return self


class Probe(_Model):
    """``softnav probe`` (docs/probe.md): the calibration sequence over [0, u_max]^N.

    The design is a scrambled Sobol sequence (scipy.stats.qmc.Sobol; ``points`` rounded up to
    a power of two), seeded by ``seed``. After every ``return_every`` design
    points the sequence steps back to ``return_fraction`` of the last point (towards zero)
    and holds there (phase "return": approached from above, it exposes hysteresis; 0: no
    returns). A point counts as settled when the mean tracker position of the last
    ``settle_window_s`` moved less than ``settle_tolerance_mm`` from the window before and
    the measured pressures less than ``settle_tolerance_kpa``, at the earliest
    ``min_hold_s`` after the command; at ``hold_max_s`` it is recorded as not settled.
    Readings at ``sample_hz``; ``realtime`` false runs the simulated robot on a fast clock.

    ``hysteresis_dip_kpa``: after each return one chamber (in turn) dips by this much and
    rises back to the return's pressure (phases "dip", "rise"). The return and the rise are
    the same pressures with that chamber approached from above and from below, so their
    pose difference is the play band times the pose's sensitivity to that chamber, free of
    the model's error (softnav.calibrate.hysteresis); 0: no pairs. The default 3 kPa is
    6x the simulated robot's 0.5 kPa band, so the dip always crosses it."""

    points: Annotated[int, Strict(), Field(ge=2, le=4096)] = 64
    seed: StrictInt = 0
    return_every: Annotated[int, Strict(), Field(ge=0)] = 4
    return_fraction: Annotated[float, Strict(), Field(ge=0, lt=1, allow_inf_nan=False)] = 0.5
    hysteresis_dip_kpa: NonNeg = 3.0
    sample_hz: Positive = 50.0
    settle_window_s: Positive = 0.3
    settle_tolerance_mm: Positive = 0.3
    settle_tolerance_kpa: Positive = 0.5
    min_hold_s: NonNeg = 0.3
    hold_max_s: Positive = 3.0
    realtime: StrictBool = True

    @model_validator(mode="after")
    def _holds(self) -> "Probe":
        problems: list[str] = []
        if self.hold_max_s < self.min_hold_s + 2 * self.settle_window_s:
            problems.append(
                f"hold_max_s = {self.hold_max_s}: must leave two settle windows after min_hold_s "
                f"(>= {self.min_hold_s + 2 * self.settle_window_s:.3g} s)"
            )
        if self.settle_window_s * self.sample_hz < 3:
            problems.append(
                f"settle_window_s = {self.settle_window_s}: fewer than 3 readings per window "
                f"at sample_hz = {self.sample_hz}"
            )
        _refuse(problems)
        return self


class View(_Model):
    """``softnav view`` (docs/view.md): frame rate (None: one frame per logged step, at the
    log's rate), the virtual camera's half field of view and ray-cast resolution, the
    checker cell on the cavity, the pointing trail, the frame size and the outside view."""

    fps: Positive | None = None
    camera_half_angle_deg: Annotated[float, Strict(), Field(gt=0, lt=80, allow_inf_nan=False)] = 35.0
    camera_pixels: Annotated[int, Strict(), Field(ge=8, le=1024)] = 160
    grid_mm: Positive = 10.0
    trail_s: NonNeg = 2.0
    width_px: Annotated[int, Strict(), Field(ge=320, le=3840)] = 1280
    height_px: Annotated[int, Strict(), Field(ge=240, le=2160)] = 720
    azimuth_deg: Finite = -60.0
    elevation_deg: Annotated[float, Strict(), Field(ge=-89, le=89, allow_inf_nan=False)] = 15.0


class Teleop(_Model):
    """``softnav teleop`` (docs/view.md): full stick deflection is ``speed_mm_s`` of the
    pointing point in the camera's image plane; no input for ``deadman_s`` (or a released
    ``deadman_button`` on a gamepad) holds the pressures; a live input runs at most
    ``max_duration_s``."""

    speed_mm_s: Positive = 20.0
    deadman_s: Positive = 1.0
    deadman_button: Annotated[int, Strict(), Field(ge=0)] = 0
    stick_deadzone: Annotated[float, Strict(), Field(ge=0, lt=1, allow_inf_nan=False)] = 0.08
    max_duration_s: Positive = 600.0
    window_hz: Positive = 10.0


class RegistrationPrior(_Model):
    """The lab's own measurement of the registration tracker <- robot base, before any
    probe (a fiducial or pointer registration, or the fixture's drawing): a rotation vector
    ``rotation_deg``, a translation ``translation_mm`` and their stated uncertainty, one
    standard deviation per axis (``rotation_sd_deg``, ``translation_sd_mm``). The
    calibration is then a MAP estimate around it (docs/calibration.md)."""

    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    translation_mm: Vec3 = (0.0, 0.0, 0.0)
    rotation_sd_deg: Positive
    translation_sd_mm: Positive


class Calibrate(_Model):
    """``softnav calibrate`` (softnav.calibrate, docs/calibration.md): which parameters the
    least-squares fit of the FEM model to probe.h5 frees, the residual weights, the held-out
    share and the starting registration.

    * ``material``: the isochoric constants of ``robot.material.law`` (neo_hooke: mu;
      mooney_rivlin: C10, C01; yeoh: C10, C20, C30); ``bulk_modulus``: K (off: K only sets
      the near-incompressibility, it is barely observable in tip poses);
    * ``fibre_modulus``: ``robot.wrapping.fibre_modulus_mpa`` (off by default: barely
      observable, see below);
    * ``gains``: per-chamber pressure gains, ``relative`` (default: N - 1 contrasts with
      their geometric mean held at 1, since a common gain trades off against the shear
      modulus), ``absolute`` (all N) or ``none``;
    * ``pressure_offsets``: per-chamber sensor zero errors b_k (``robot.chamber_offsets_kpa``);
    * ``geometry``: which of each chamber's moulded dimensions are free
      (``robot.geometry.chambers``: core-pin radius, wall, centre radius, centre angle);
    * ``registration``: the 6-dof rigid map tracker <- robot base; ``coil_offset``: the
      sensor coil's offset along the tip axis. Their starting values (and, in a calibrated
      config, the fitted ones) are ``registration_rotation_deg`` (a rotation vector),
      ``registration_translation_mm`` and ``coil_offset_mm``.

    Residuals: position error / ``position_sigma_mm`` and axis error (rad) /
    ``axis_sigma_deg``. ``holdout_fraction`` of the probe points (drawn with ``seed``) are
    left out of the fit and used for validation; ``max_evaluations`` bounds the model
    evaluations of the fit; ``min_points`` is the fewest fit points per free parameter.

    ``registration_prior``: the lab's measured registration and its uncertainty
    (:class:`RegistrationPrior`); the fit's registration is a MAP estimate around it (None:
    maximum likelihood). ``max_correlation``: a free parameter whose posterior correlation
    with another exceeds it in magnitude is reported as not identifiable and held at its
    prior (the registration's) or initial value (the others), not fitted to noise.
    ``pressure_offset_sd_kpa``: with ``pressure_offsets``, the sensors' stated zero
    uncertainty as the zero errors' prior (an explicit term for an error the model would
    otherwise put into the registration's tilt)."""

    material: StrictBool = True
    bulk_modulus: StrictBool = False
    # off: the wrap is ~1e6 x stiffer than the silicone, so tip poses barely see E_f (on
    # the ci robot its fitted std was 20 x its value; docs/calibration.md)
    fibre_modulus: StrictBool = False
    gains: Literal["none", "relative", "absolute"] = "relative"
    # off: a zero error of a chamber's sensor; observable, but it trades off against the
    # registration tilt and the gain contrasts (docs/calibration.md)
    pressure_offsets: StrictBool = False
    # per-chamber geometry (robot.geometry.chambers), any of "inner_radius" (core pin),
    # "wall" (thickness), "radial" (centre radius), "angle" (centre angle, N - 1 contrasts);
    # sensitivities by the semi-analytic shape derivative (softnav.calibrate.forward)
    geometry: tuple[Literal["inner_radius", "wall", "radial", "angle"], ...] = ()
    registration: StrictBool = True
    coil_offset: StrictBool = True
    registration_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    registration_translation_mm: Vec3 = (0.0, 0.0, 0.0)
    coil_offset_mm: Finite = 0.0
    # the plant's per-reading tracker noise (plant.position_noise_mm, axis_noise_deg): only
    # their ratio weighs position against axis; the parameter std is rescaled by the
    # fit's residual variance
    position_sigma_mm: Positive = 0.5
    axis_sigma_deg: Positive = 0.3
    holdout_fraction: Annotated[float, Strict(), Field(ge=0, lt=0.9, allow_inf_nan=False)] = 0.25
    seed: StrictInt = 0
    max_evaluations: PosInt = 40
    min_points: Annotated[float, Strict(), Field(ge=1, allow_inf_nan=False)] = 1.0
    settled_only: StrictBool = True
    #: the body's play band (softnav.calibrate.hysteresis, docs/calibration.md "The open-loop
    #: floor"): fitted after the model to the probe's sequence of held points, written to
    #: calibrated.yaml as ``hysteresis_kpa`` (the full band), which the open-loop feedforward
    #: inverts (softnav.control.openloop.InversePlay); 0: no inversion
    hysteresis: StrictBool = True
    hysteresis_kpa: NonNeg = 0.0
    registration_prior: RegistrationPrior | None = None
    #: the pressure sensors' stated zero uncertainty (1 sd, kPa): with ``pressure_offsets``
    #: the fitted zero errors b_k get the prior N(0, sd^2) (None: no prior)
    pressure_offset_sd_kpa: Positive | None = None
    #: the model's discretisation error as a relative stiffness (1 sd): a common scale of
    #: every modulus, which no tip pose separates from the shear modulus, so it adds
    #: in quadrature to the fitted moduli's relative std (None: 0)
    stiffness_model_sd: Annotated[float, Strict(), Field(gt=0, lt=1, allow_inf_nan=False)] | None = None
    #: the chambers' moulded angular placement (1 sd of their mean, deg): a rotation of
    #: every chamber about the axis acts on the tip poses as the registration's rotation
    #: about z does, so it is marginalised there (None: 0)
    chamber_angle_sd_deg: Positive | None = None
    max_correlation: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] = 0.99

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # new keys at their defaults stay out of dumps: existing configs keep their hashes
        d = handler(self)
        for key in ("registration_prior", "pressure_offset_sd_kpa", "stiffness_model_sd", "chamber_angle_sd_deg"):
            if d.get(key) is None:
                d.pop(key, None)
        if d.get("max_correlation") == 0.99:
            d.pop("max_correlation", None)
        if d.get("hysteresis") is True:
            d.pop("hysteresis", None)
        if not d.get("hysteresis_kpa"):
            d.pop("hysteresis_kpa", None)
        if not d.get("geometry"):  # no chamber dimension freed
            d.pop("geometry", None)
        return d


class Rom(_Model):
    """The hyper-reduced online model (``softnav rom``, softnav.rom, docs/rom.md): local
    affine bases on a lattice of full FEM states (``lattice_levels``, softnav.rom.local),
    the rubber cells sampled per lattice box by ECSW (``local_ecsw_tolerance``). Measured
    on the paper robot (benchmarks/bench_rom.py, 20 random held-out pressures): tip max
    0.181 mm, axis max 0.136 deg; a warm step 12.2 ms against the full FEM's 99 ms; ~300 s
    to build on 2 workers (idle). Validated at ``validation_points`` random pressures
    (``seed``)."""

    validation_points: Annotated[int, Strict(), Field(ge=0)] = 6
    seed: StrictInt = 0
    #: the local lattice's levels per chamber as fractions of u_max, from 0 to 1, graded
    #: towards 0 where the rings switch between slack and taut (measured: the uniform-ish
    #: 8 levels 0, .1, .25, ... gave 0.31 mm at 1.1 kPa; these 9 give 0.17 mm)
    lattice_levels: list[Finite] = [0.0, 0.04, 0.1, 0.2, 0.35, 0.5, 0.65, 0.8, 1.0]
    #: the local model's ECSW of the rubber cells per lattice box (softnav.rom.box_ecsw),
    #: relative tolerance in the energy norm; null: every cell (the fibre points and faces are
    #: always complete). Measured on the paper robot (prototype, 20 held-out points):
    #: 5e-4 keeps 276-350 of 1152 cells, tip error max 0.177 mm, a warm step 15.8 ms (every
    #: cell: 0.171 mm, 74 ms); 1e-3 keeps 224-301, 0.318 mm, 14.2 ms
    local_ecsw_tolerance: Annotated[float, Strict(), Field(gt=0, lt=1, allow_inf_nan=False)] | None = 5e-4

    @model_validator(mode="after")
    def _check_levels(self):
        lv = self.lattice_levels
        if len(lv) < 2 or lv[0] != 0.0 or lv[-1] != 1.0 or any(b <= a for a, b in itertools.pairwise(lv)):
            raise ValueError(
                f"rom.lattice_levels = {lv}: needs increasing fractions of u_max from 0.0 to 1.0 (at least two)"
            )
        return self


class Config(_Model):
    """A whole softnav config file: the robot and every stage's section."""

    name: StrictStr
    robot: Robot
    solver: Solver = Solver()
    sweep: Sweep = Sweep()
    lookup: Lookup = Lookup()
    cavity: Cavity = Cavity()
    controller: Controller = Controller()
    trajectory: Trajectory = Trajectory()
    plant: Plant = Plant()
    track: Track = Track()
    view: View = View()
    teleop: Teleop = Teleop()
    probe: Probe = Probe()
    tracker: Tracker = Tracker()
    calibrate: Calibrate = Calibrate()
    rom: Rom = Rom()

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        # default probe, calibrate, rom and tracker sections stay out of dumps: existing configs keep
        # their hash (the report's key is the whole config)
        d = handler(self)
        if self.probe == Probe():
            d.pop("probe", None)
        if self.calibrate == Calibrate():
            d.pop("calibrate", None)
        if self.rom == Rom():
            d.pop("rom", None)
        if self.tracker == Tracker():
            d.pop("tracker", None)
        if self.lookup == Lookup():
            d.pop("lookup", None)
        return d

    @model_validator(mode="after")
    def _cross_field(self) -> "Config":
        # every rule between sections, all reported at once
        _refuse(
            self._plant_robot()
            + self._sweep_within_limits()
            + self._cross_sections()
            + self._reduced_models()
            + self._cavity_holds_robot()
        )
        return self

    def _plant_robot(self) -> list[str]:
        problems: list[str] = []
        pr, n = self.plant.robot, self.robot.geometry.n_chambers
        if pr is None:
            return []
        if pr.geometry.n_chambers != n:
            problems.append(f"plant.robot.geometry.n_chambers = {pr.geometry.n_chambers}: the model has {n} chambers")
        if pr.u_max_kpa < self.robot.u_max_kpa:
            problems.append(
                f"plant.robot.u_max_kpa = {pr.u_max_kpa}: below robot.u_max_kpa = {self.robot.u_max_kpa} "
                "(the truth sweep must cover the commanded workspace)"
            )
        return problems

    def _sweep_within_limits(self) -> list[str]:
        problems: list[str] = []
        umax, s = self.robot.u_max_kpa, self.sweep
        if s.upper_kpa is not None and s.upper_kpa > umax:
            problems.append(f"sweep.upper_kpa = {s.upper_kpa}: above robot.u_max_kpa = {umax}")
        top = (umax if s.upper_kpa is None else s.upper_kpa) if s.levels_kpa is None else max(s.levels_kpa, default=0.0)
        if s.common_kpa and s.common_kpa + top > umax * (1 + 1e-12):
            problems.append(
                f"sweep.common_kpa = {s.common_kpa}: with the grid's top {top} kPa above robot.u_max_kpa = {umax}"
            )
        if s.levels_kpa is not None and max(s.levels_kpa, default=0.0) > umax:
            problems.append(f"sweep.levels_kpa: {max(s.levels_kpa)} kPa is above robot.u_max_kpa = {umax}")
        if s.common_levels is not None and (s.levels_kpa is not None or s.upper_kpa is not None or s.common_kpa):
            problems.append(
                f"sweep.common_levels = {s.common_levels}: needs a uniform grid from 0 to u_max "
                "(no sweep.levels_kpa, upper_kpa or common_kpa)"
            )
        n = self.robot.geometry.n_chambers
        if len(s.chambers) != 2 or len(set(s.chambers)) != 2 or not all(0 <= c < n for c in s.chambers):
            problems.append(f"sweep.chambers = {list(s.chambers)}: need two different chambers in 0..{n - 1}")
        if s.levels_kpa is not None and (len(s.levels_kpa) < 2 or list(s.levels_kpa) != sorted(set(s.levels_kpa))):
            problems.append(f"sweep.levels_kpa = {list(s.levels_kpa)}: need two or more increasing values")
        for key in ("chamber_gains", "chamber_offsets_kpa"):
            v = getattr(self.robot, key)
            if v is not None and len(set(v)) > 1 and s.symmetry_copies:
                problems.append(
                    f"robot.{key} = {list(v)}: unequal values break the N-fold symmetry; "
                    "set sweep.symmetry_copies: false"
                )
        return problems

    def _cross_sections(self) -> list[str]:
        problems: list[str] = []
        n, umax = self.robot.geometry.n_chambers, self.robot.u_max_kpa
        c, tr, pl = self.controller, self.track, self.plant
        if c.h_min is not None and c.h_min <= n:
            problems.append(f"controller.h_min = {c.h_min}: must exceed the number of chambers ({n})")
        budget = tr.timeout_s * (1 + tr.retries)
        if budget >= pl.watchdog_s:
            problems.append(
                f"track.timeout_s = {tr.timeout_s}: timeout_s * (1 + retries) = {budget:.3g} s must stay below "
                f"plant.watchdog_s = {pl.watchdog_s} (a retried setpoint must arrive before the watchdog vents)"
            )
        if tr.clock_tolerance_s <= budget:
            problems.append(
                f"track.clock_tolerance_s = {tr.clock_tolerance_s}: must exceed timeout_s * (1 + retries) = "
                f"{budget:.3g} s (a retried GET_POSE is answered with the first attempt's timestamp)"
            )
        if tr.innovation_window_s * tr.rate_hz < 5:
            problems.append(
                f"track.innovation_window_s = {tr.innovation_window_s}: fewer than 5 readings per window "
                f"at track.rate_hz = {tr.rate_hz}"
            )
        if c.online_budget_s is not None and c.online_budget_s >= 1.0 / tr.rate_hz:
            problems.append(
                f"controller.online_budget_s = {c.online_budget_s}: must stay below one control period "
                f"(1 / track.rate_hz = {1.0 / tr.rate_hz:.3g} s)"
            )
        if pl.hysteresis_kpa >= umax:
            problems.append(f"plant.hysteresis_kpa = {pl.hysteresis_kpa}: must be below robot.u_max_kpa = {umax}")
        if pl.tracker_timeout_s <= 2.0 / tr.rate_hz:
            problems.append(
                f"plant.tracker_timeout_s = {pl.tracker_timeout_s}: must exceed two control periods "
                f"(2 / track.rate_hz = {2.0 / tr.rate_hz:.3g} s): the loop reads one pose per period"
            )
        if pl.sensor_tolerance_kpa is not None and pl.sensor_tolerance_kpa >= umax:
            problems.append(
                f"plant.sensor_tolerance_kpa = {pl.sensor_tolerance_kpa}: must be below robot.u_max_kpa = {umax}"
            )
        if pl.pv_tolerance_kpa <= 6.0 * pl.sensor_noise_kpa:
            problems.append(
                f"plant.pv_tolerance_kpa = {pl.pv_tolerance_kpa}: must exceed 6 x plant.sensor_noise_kpa "
                f"= {6.0 * pl.sensor_noise_kpa:.3g} (the P-V check must not trip on sensor noise)"
            )
        if c.du_max_kpa is not None and c.du_max_kpa > umax:
            problems.append(f"controller.du_max_kpa = {c.du_max_kpa}: above robot.u_max_kpa = {umax}")
        return problems

    def _reduced_models(self) -> list[str]:
        problems: list[str] = []
        # a reduced model is built from its sweep's displacement snapshots (softnav rom); the
        # truth sweep takes its sweep section from this one (plant_config)
        if not self.sweep.store_displacements:
            if self.controller.jacobian == "online":
                problems.append(
                    "controller.jacobian = 'online': needs the reduced model of the controller's sweep, "
                    "built from its displacements; set sweep.store_displacements: true"
                )
            if self.plant.model == "rom":
                problems.append(
                    "plant.model = 'rom': needs the reduced model of the truth sweep, built from its "
                    "displacements; set sweep.store_displacements: true"
                )
        return problems

    def _cavity_holds_robot(self) -> list[str]:
        # the robot at rest (straight, base at the origin, axis +z) inside the sphere with
        # REST_CLEARANCE_MM around it; a mesh cavity is checked where its file is read
        # (softnav.stages.lookup.check_holds_robot)
        cav = self.cavity
        if cav.shape != "sphere":
            return []
        robots = [("robot", self.robot)] + ([("plant.robot", self.plant.robot)] if self.plant.robot else [])
        problems = []
        for key, robot in robots:
            far = sphere_rest_distance_mm(cav.center_mm, robot.geometry)
            if far + REST_CLEARANCE_MM > 0.5 * cav.diameter_mm:
                g = robot.geometry
                problems.append(
                    f"cavity.diameter_mm = {cav.diameter_mm}: too small to hold {key} at rest with "
                    f"{REST_CLEARANCE_MM:g} mm clearance (base at z = 0, length_mm = {g.length_mm}, outer_radius_mm = "
                    f"{g.outer_radius_mm}, cavity.center_mm = {list(cav.center_mm)}): needs >= "
                    f"{2 * (far + REST_CLEARANCE_MM):.4g}"
                )
        return problems

    def referenced_files(self) -> dict[str, str]:
        """``{dotted key: file name}`` of the files this config refers to (as written)."""
        files = {}
        if self.cavity.shape == "mesh" and self.cavity.mesh_file:
            files["cavity.mesh_file"] = self.cavity.mesh_file
        if self.trajectory.kind == "csv" and self.trajectory.csv_file:
            files["trajectory.csv_file"] = self.trajectory.csv_file
        return files


_TYPE_ERRORS = {"float_type", "int_type", "bool_type", "string_type", "int_from_float"}
_KINDS = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}
_KEYED = re.compile(r"^[A-Za-z_][\w.]*(?= = |: )")


def pressure_ceiling_kpa(cfg: Config) -> float:
    """The highest pressure the host commands and the pump holds, on the pump sensors' scale:
    ``robot.u_max_kpa`` less the sensors' stated tolerance ``plant.sensor_tolerance_kpa``, so
    that the true pressure stays <= u_max."""
    return cfg.robot.u_max_kpa - (cfg.plant.sensor_tolerance_kpa or 0.0)


def _items(e) -> list[str]:
    """One ``key = value: message`` item per problem of one pydantic error."""
    loc = ".".join(str(p) for p in e["loc"])
    msg = e["msg"].removeprefix("Value error, ")
    val = e.get("input")
    if e["type"] in _TYPE_ERRORS and type(val) in _KINDS:
        msg += f", not {_KINDS[type(val)]}"  # strict: no conversion between strings, numbers and booleans
    if e["type"] == "value_error" and isinstance(val, dict):
        # a model's own rules: each problem names its key relative to the model at ``loc``
        return [_keyed(loc, problem) for problem in msg.split(PROBLEM_SEP)]
    if not loc:
        return [msg]
    if isinstance(val, (dict, list, tuple)) or val is None:
        return [f"{loc}: {msg}"]
    return [f"{loc} = {val!r}: {msg}"]


def _keyed(loc: str, problem: str) -> str:
    if not loc or problem.startswith(loc + "."):
        return problem
    return f"{loc}.{problem}" if _KEYED.match(problem) else f"{loc}: {problem}"


def format_errors(path: str | Path, err: ValidationError) -> str:
    """Every problem of a validation error on one line: ``FILE: ITEM`` for one,
    ``FILE: N errors: ITEM; ITEM; ...`` for more, each ITEM ``key = value: message``."""
    return join_items(path, [item for e in err.errors() for item in _items(e)])


def join_items(path: str | Path, items: list[str]) -> str:
    """``FILE: ITEM`` for one item, ``FILE: N errors: ITEM; ITEM; ...`` for more."""
    if len(items) == 1:
        return f"{path}: {items[0]}"
    return f"{path}: {len(items)} errors: " + "; ".join(items)


class _UniqueKeyLoader(yaml.SafeLoader):
    pass


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise ConfigError(f"duplicate key {key!r} at line {key_node.start_mark.line + 1}")
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def read_yaml(path: str | Path) -> dict:
    """Parse a YAML mapping, refusing duplicate keys; errors name the file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(
            f"{path}: line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x}); save the file as UTF-8"
        ) from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}:{where}: malformed YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def load_config(path: str | Path) -> Config:
    """Read and validate a softnav config file; raise ConfigError with one line on bad input."""
    path = Path(path)
    data = _with_base(read_yaml(path), path)
    data.setdefault("name", path.stem)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_errors(path, err)) from None
    for key, name in cfg.referenced_files().items():
        ref = resolve_file(name, path.parent)
        if not ref.is_file():
            raise ConfigError(f"{path}: {key} = {name!r}: no such file ({ref})")
    return cfg


def resolve_file(name: str | Path, base_dir: str | Path | None) -> Path:
    """A file named in a config: absolute, or relative to the config file's folder."""
    p = Path(name)
    return p if p.is_absolute() or base_dir is None else Path(base_dir) / p


# ----------------------------------------------------------------------------- overlays


#: top-level key of an overlay file (``softnav calibrate``'s calibrated.yaml): the config it extends
EXTENDS_KEY = "extends"
#: top-level key naming the config an overlay was fitted on (informational)
OVERLAY_OF_KEY = "overlay_of"


def absolutise_files(data: dict, base_dir: Path) -> dict:
    """Make the config's file references (cavity.mesh_file, trajectory.csv_file) absolute so
    that the config is read from any folder or worker (a variant, a base of ``extends``)."""
    out = copy.deepcopy(data)
    for section, key in (("cavity", "mesh_file"), ("trajectory", "csv_file")):
        sec = out.get(section)
        if isinstance(sec, dict) and isinstance(sec.get(key), str) and not Path(sec[key]).is_absolute():
            sec[key] = str((Path(base_dir) / sec[key]).resolve())
    return out


def deep_merge(base: dict, over: Mapping) -> dict:
    """``base`` with the values of ``over`` (mappings merged key by key, anything else replaced)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def config_overlay(old: Config, new: Config) -> dict:
    """The values of ``new`` that differ from ``old``, nested as in a config file (lists whole)."""

    def diff(a, b) -> dict:
        out = {}
        for k, v in b.items():
            if isinstance(v, dict) and isinstance(a.get(k), dict):
                sub = diff(a[k], v)
                if sub:
                    out[k] = sub
            elif a.get(k) != v:
                out[k] = v
        return out

    return diff(old.model_dump(mode="json"), new.model_dump(mode="json"))


def overlay_config(base: Config, overlay: Mapping, source: Path | str = "overlay") -> Config:
    """``base`` with ``overlay`` (a nested mapping of config values) applied and validated;
    a value the overlay makes invalid is a ConfigError naming ``source``."""
    data = deep_merge(base.model_dump(mode="json"), overlay)
    try:
        return Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_errors(Path(source), err)) from None


def read_overlay(path: Path) -> dict:
    """The values of an overlay file (``extends`` and ``overlay_of`` left out)."""
    data = read_yaml(path)
    return {k: v for k, v in data.items() if k not in (EXTENDS_KEY, OVERLAY_OF_KEY)}


def _with_base(data: dict, path: Path, depth: int = 0) -> dict:
    """``data`` of the config file ``path`` merged over the config it ``extends`` (if any;
    relative to ``path``'s folder, the base's own file references made absolute)."""
    of = data.pop(OVERLAY_OF_KEY, None)
    name = data.pop(EXTENDS_KEY, None)
    if name is None:
        if of is not None:
            raise ConfigError(
                f"{path}: an overlay of config {of!r} with no {EXTENDS_KEY}: key; "
                f"add `{EXTENDS_KEY}: PATH` naming the config it was fitted on"
            )
        return data
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{path}: {EXTENDS_KEY} = {name!r}: expected the path of a config file")
    if depth >= 8:
        raise ConfigError(f"{path}: {EXTENDS_KEY}: more than 8 levels (a loop?)")
    base_path = resolve_file(name, path.parent)
    if not base_path.is_file():
        raise ConfigError(f"{path}: {EXTENDS_KEY} = {name!r}: no such file ({base_path})")
    base = _with_base(read_yaml(base_path), base_path, depth + 1)
    base.setdefault("name", base_path.stem)
    return deep_merge(absolutise_files(base, base_path.parent), data)
