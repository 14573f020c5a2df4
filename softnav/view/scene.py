"""Pure geometry of the views: the camera image of the cavity, the FOV footprint, the deformed body.

Camera view (paper Fig. 3a): the virtual camera sits at the measured tip position with the
frame of :func:`softnav.geometry.frames.tip_frame` (columns ``x_L, y_L, z_L``); a world point
``x`` has camera coordinates ``x_c = R^T (x - p)`` and the normalised image point
``(x_c / z_c, y_c / z_c)`` (:mod:`softnav.control.camera`, focal length 1). The image shows
``+x_L`` to the right and ``+y_L`` up, so the tele-operator's "right" and "up" are ``+x_L``
and ``+y_L``. The pointing point lies on ``z_L`` and projects to the image origin. A ray
cone of half-angle alpha about ``z_L`` projects to the circle of radius ``tan(alpha)``: the
kinematic FOV cone's footprint on S (:func:`fov_footprint`).

The cavity in the camera view is ray cast per pixel (:func:`cast_image`): the first hit of
each pixel's ray on S, shaded by the angle of incidence (a head light at the camera) and by
a 3-D checker of ``grid_mm`` cells, so that motion reads. On the sphere the cast is
analytic (160 x 160 rays in ~3 ms); a mesh cavity costs O(rays x faces).

Deformed body: :class:`SweepBody` interpolates the sweep's stored nodal displacements in
pressure space (choice and reason in its docstring); :class:`ArcBody` is the fallback when
the sweep stores none, a constant-curvature tube through the tracker's tip axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softnav.control.camera import camera_coordinates, pinhole
from softnav.geometry.frames import tip_frame

#: VTK hexahedron faces, outward for a positive Jacobian
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])


# ------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Shot:
    """The virtual camera of one step: origin (tip position) and frame (columns x_L, y_L, z_L)."""

    origin: np.ndarray
    rotation: np.ndarray

    @classmethod
    def from_pose(cls, tip_position, tip_axis) -> Shot | None:
        """The camera of a tracker pose; None when the pose is missing or the frame singular."""
        p, a = np.asarray(tip_position, float), np.asarray(tip_axis, float)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(a))) or np.linalg.norm(a) == 0:
            return None
        try:
            return cls(p, tip_frame(a / np.linalg.norm(a)))
        except ValueError:
            return None

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) normalised image points (NaN behind the camera) of world points (n, 3)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        image, _ = pinhole(camera_coordinates(pts, self.origin, self.rotation))
        return image


def pixel_rays(shot: Shot, half_extent: float, pixels: int) -> np.ndarray:
    """(pixels * pixels, 3) world ray directions of an image grid over ``[-e, e]^2``; row 0
    is the top of the image (largest y)."""
    c = (np.arange(pixels) + 0.5) / pixels * 2.0 - 1.0
    xs, ys = np.meshgrid(c * half_extent, -c * half_extent)
    d_cam = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1)
    return d_cam @ shot.rotation.T


def checker(points: np.ndarray, cell_mm: float) -> np.ndarray:
    """(n,) 0/1: parity of the 3-D grid cell of ``cell_mm`` holding each point."""
    idx = np.floor(np.asarray(points, float) / cell_mm).astype(np.int64)
    return (idx.sum(axis=1) & 1).astype(float)


def cast_image(cavity, shot: Shot, half_extent: float, pixels: int, grid_mm: float) -> np.ndarray:
    """(pixels, pixels, 3) float RGB in [0, 1] of the cavity seen by the camera.

    Each pixel's ray is intersected with S; brightness ``0.25 + 0.75 |cos i|`` (i: angle
    between the ray and the surface normal) times 0.78 on odd checker cells, dimmed with
    distance beyond 150 mm; a miss is black.
    """
    dirs = pixel_rays(shot, half_extent, pixels)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = cavity.intersect(np.broadcast_to(shot.origin, dirs.shape), dirs)
    ok = hits.hit
    cos_i = np.abs(np.einsum("ij,ij->i", np.nan_to_num(hits.normal), dirs))
    shade = 0.25 + 0.75 * cos_i
    shade *= 1.0 - 0.22 * checker(np.nan_to_num(hits.points), grid_mm)
    shade *= np.clip(150.0 / np.maximum(np.nan_to_num(hits.distance, nan=1.0), 1.0), 0.45, 1.0) ** 0.5
    shade[~ok] = 0.0
    tissue = np.array([0.93, 0.62, 0.55])
    return (shade[:, None] * tissue).reshape(pixels, pixels, 3)


def fov_footprint(cavity, shot: Shot, alpha_deg: float, n: int = 72) -> np.ndarray:
    """(n, 3) the kinematic FOV cone's footprint on S: rays at ``alpha_deg`` from ``z_L``
    around the axis, cast onto S (NaN rows where a ray misses)."""
    phi = np.linspace(0.0, 2.0 * np.pi, n)
    t = math.tan(math.radians(alpha_deg))
    d_cam = np.stack([t * np.cos(phi), t * np.sin(phi), np.ones(n)], axis=1)
    dirs = d_cam @ shot.rotation.T
    hits = cavity.intersect(np.broadcast_to(shot.origin, dirs.shape), dirs)
    return hits.points


# ------------------------------------------------------------------------- outside view


@dataclass(frozen=True)
class OrthoView:
    """A fixed orthographic view: the eye direction from azimuth / elevation (deg)."""

    azimuth_deg: float = -60.0
    elevation_deg: float = 15.0

    @property
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, eye) unit vectors; ``eye`` points from the scene to the viewer."""
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        eye = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        right = np.cross([0.0, 0.0, 1.0], eye)
        right /= np.linalg.norm(right)
        return right, np.cross(eye, right), eye

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) screen coordinates (mm) and (n,) depth towards the viewer."""
        r, u, e = self.basis
        p = np.asarray(points, float).reshape(-1, 3)
        return np.stack([p @ r, p @ u], axis=1), p @ e


def boundary_quads(hexes: np.ndarray) -> np.ndarray:
    """(f, 4) node indices (the corners) of the hexahedral mesh's boundary faces (outward);
    hexes (h, 8) or (h, 20), VTK order (a quadratic cell's corners come first)."""
    faces = np.asarray(hexes)[:, :8][:, HEX_FACES].reshape(-1, 4)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


def shade_quads(points: np.ndarray, quads: np.ndarray, view: OrthoView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(polygons (f, 4, 2), brightness (f,), order) of a quad surface in the view, far first;
    back faces are dropped."""
    screen, depth = view.project(points)
    q = points[quads]
    normal = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    norm = np.linalg.norm(normal, axis=1)
    normal /= np.where(norm > 0, norm, 1.0)[:, None]
    _, _, eye = view.basis
    facing = normal @ eye
    keep = np.flatnonzero(facing > 0)
    order = keep[np.argsort(depth[quads[keep]].mean(axis=1))]
    return screen[quads[order]], 0.35 + 0.65 * facing[order], order


# ------------------------------------------------------------------------- bodies


class SweepBody:
    """The deformed FEM mesh at a pressure vector, from the sweep's stored displacements.

    Interpolation (the choice): the sweep solves the grid of two chambers ``(c0, c1)`` with
    the others at 0; the other sectors are exact rotated copies (N-fold symmetry). For a
    general ``u``, the common mode ``m = min(u)`` is taken out: ``r = u - m`` has a zero
    chamber, so it lies on one sector plane; rotated into the solved sector it is
    interpolated **bilinearly** on the grid levels (exact at every solved sample,
    continuous across cells and across sector planes, where the pressures agree), and
    the field is rotated back (nodes permuted by the mesh's rotation symmetry). Bilinear,
    not the plant's Hermite table: the view needs a continuous, cheap (4 fields per frame),
    never-overshooting shape, and it draws no quantity the controller uses. The common
    mode (equal pressure in every chamber: an elongation of a few mm, with no stored
    displacement sensitivity) is neglected; the frame says so and the gap between the
    interpolated tip and the tracker's tip is the measure of it (:meth:`tip`).
    """

    source = "sweep FEM displacements, bilinear in pressure (common mode neglected)"

    def __init__(self, mesh, samples: dict, displacement: np.ndarray, attrs: dict, chambers=(0, 1), frame=None) -> None:
        from softnav.sweep.grid import rotation_z

        self.mesh = mesh
        X = np.asarray(mesh.points, float)
        self.quads = boundary_quads(np.asarray(mesh.hexes))
        self.n = int(mesh.n_chambers)
        self.c0, self.c1 = int(chambers[0]), int(chambers[1])
        others = [c for c in range(self.n) if c not in (self.c0, self.c1)]
        self.c_zero = others[0] if others else None
        from softnav.io.schema import grid_rows

        p = np.asarray(samples["pressure_kpa"], float)[grid_rows(samples)]
        disp = np.asarray(displacement, float)
        if disp.shape[0] != p.shape[0] or disp.shape[1] != len(X):
            raise ValueError(f"displacements {disp.shape} do not match {p.shape[0]} grid rows x {len(X)} nodes")
        # every sector solved (a sweep without symmetry copies: unequal gains, a calibrated
        # model): sector z (chamber z at zero) has its own grid over chambers (z + 1, z + 2)
        # (rows with no chamber at zero, the common-mode layers of sweep.common_levels, lie on
        # no sector plane: the view neglects the common mode, so they are not drawn from)
        zero = p == 0.0
        on_plane = zero.any(axis=1) if self.c_zero is not None else np.ones(len(p), bool)
        self.per_sector = self.c_zero is not None and bool(np.any(on_plane & (p[:, self.c_zero] > 0.0)))
        levels = attrs.get("grid_levels_kpa")
        self.levels = np.unique(p[on_plane, self.c0]) if levels is None else np.asarray(levels, float)
        nl = len(self.levels)
        self.grids = np.full((self.n if self.per_sector else 1, nl, nl, len(X), 3), np.nan)
        for row in range(p.shape[0]):
            sectors: list = []
            if self.per_sector:
                sectors = list(np.flatnonzero(zero[row]))
            elif self.c_zero is None or zero[row, self.c_zero]:  # the solved sector's rows only (c_zero at 0)
                sectors = [None]
            for z in sectors:
                a, b = self._sector_axes(z)
                i = int(np.argmin(np.abs(self.levels - p[row, a])))
                j = int(np.argmin(np.abs(self.levels - p[row, b])))
                self.grids[0 if z is None else z, i, j] = disp[row]
        self.rotations, self.perms = [np.eye(3)], [np.arange(len(X))]
        if not self.per_sector:
            # node permutation of each sector rotation: node a moves to node perm[k][a]
            from scipy.spatial import cKDTree

            tree = cKDTree(X)
            scale = float(np.ptp(X, axis=0).max())
            self.rotations, self.perms = [], []
            for k in range(self.n):
                R = rotation_z(2.0 * math.pi * k / self.n)
                dist, perm = tree.query(X @ R.T)
                if dist.max() > 1e-6 * scale:
                    raise ValueError(
                        f"the mesh is not {self.n}-fold symmetric (node {dist.argmax()} off by {dist.max()} mm)"
                    )
                self.rotations.append(R)
                self.perms.append(perm)
        # the frame drawn in: x -> R x + t (the calibrated model's registration: the body in the
        # tracker's frame with the cavity and the readings), else the robot's base frame
        self.frame_R = np.eye(3) if frame is None else np.asarray(frame[0], float)
        self.frame_t = np.zeros(3) if frame is None else np.asarray(frame[1], float)
        self.points = X @ self.frame_R.T + self.frame_t  # reference positions, drawn frame
        if frame is not None:
            self.source += ", in the tracker frame (calibrated registration)"

    def _sector_axes(self, z) -> tuple[int, int]:
        """The two grid chambers of sector z (None: the solved sector's c0, c1)."""
        if z is None:
            return self.c0, self.c1
        return (int(z) + 1) % self.n, (int(z) + 2) % self.n

    def _bilinear(self, a: float, b: float, grid: np.ndarray) -> np.ndarray:
        lv = self.levels
        a, b = float(np.clip(a, lv[0], lv[-1])), float(np.clip(b, lv[0], lv[-1]))
        i = int(np.clip(np.searchsorted(lv, a) - 1, 0, len(lv) - 2))
        j = int(np.clip(np.searchsorted(lv, b) - 1, 0, len(lv) - 2))
        s = (a - lv[i]) / (lv[i + 1] - lv[i])
        t = (b - lv[j]) / (lv[j + 1] - lv[j])
        corners = [(i, j, (1 - s) * (1 - t)), (i + 1, j, s * (1 - t)), (i, j + 1, (1 - s) * t), (i + 1, j + 1, s * t)]
        total, acc = 0.0, np.zeros(grid.shape[2:])
        for ci, cj, w in corners:
            f = grid[ci, cj]
            if w > 0 and np.all(np.isfinite(f)):  # a failed sample: renormalise over the others
                acc += w * f
                total += w
        return acc / total if total > 0 else np.zeros(grid.shape[2:])

    def displacement(self, u) -> np.ndarray:
        """(nodes, 3) interpolated displacement at chamber pressures ``u`` (kPa), in the
        drawn frame."""
        u = np.nan_to_num(np.asarray(u, float))
        r = u - u.min()
        if self.per_sector:
            z = int(np.argmin(u))
            a, b = self._sector_axes(z)
            return self._bilinear(r[a], r[b], self.grids[z]) @ self.frame_R.T
        if self.c_zero is None:
            k = 0
        else:
            z = int(np.argmin(u))
            k = (z - self.c_zero) % self.n
        s = np.roll(r, -k)  # in the solved sector: chamber c_zero at 0
        d = self._bilinear(s[self.c0], s[self.c1], self.grids[0])
        out = np.empty_like(d)
        out[self.perms[k]] = d @ self.rotations[k].T
        return out @ self.frame_R.T

    def deformed(self, u, tip_position=None, tip_axis=None) -> np.ndarray:
        """(nodes, 3) deformed node positions at ``u`` (the pose arguments are unused)."""
        return self.points + self.displacement(u)

    def tip(self, u) -> np.ndarray:
        """(3,) centroid of the interpolated tip face at ``u``."""
        return self.deformed(u)[np.asarray(self.mesh.tip_nodes)].mean(axis=0)


class ArcBody:
    """Fallback body when the sweep stores no displacements: a tube of the robot's outer
    radius along a constant-curvature arc of the body length from the base (origin, +z),
    ending on the tracker's tip axis (bending = angle of the axis from +z)."""

    source = "constant-curvature arc through the tracker axis (sweep stores no displacements)"

    def __init__(self, length_mm: float, radius_mm: float, rings: int = 24, around: int = 16, frame=None) -> None:
        self.length, self.radius, self.rings, self.around = float(length_mm), float(radius_mm), rings, around
        # the drawn frame x -> R x + t (as SweepBody): the base at t, the tracker's axis
        # carried back into the base frame to bend the arc
        self.frame_R = np.eye(3) if frame is None else np.asarray(frame[0], float)
        self.frame_t = np.zeros(3) if frame is None else np.asarray(frame[1], float)
        i, j = np.meshgrid(np.arange(rings - 1), np.arange(around), indexing="ij")
        a = i * around + j
        b = i * around + (j + 1) % around
        self.quads = np.stack([a, b, b + around, a + around], axis=-1).reshape(-1, 4)

    def deformed(self, u, tip_position=None, tip_axis=None) -> np.ndarray:
        """(rings * around, 3) tube points for the tracker's tip axis."""
        axis = np.array([0.0, 0.0, 1.0]) if tip_axis is None else np.nan_to_num(np.asarray(tip_axis, float))
        axis = self.frame_R.T @ (axis / (np.linalg.norm(axis) or 1.0))
        theta = math.acos(float(np.clip(axis[2], -1.0, 1.0)))
        phi = math.atan2(axis[1], axis[0])
        s = np.linspace(0.0, self.length, self.rings)
        if theta < 1e-6:
            x, z, ang = np.zeros_like(s), s, np.zeros_like(s)
        else:
            rho = self.length / theta
            ang = s / rho
            x, z = rho * (1 - np.cos(ang)), rho * np.sin(ang)
        c, sn = math.cos(phi), math.sin(phi)
        centre = np.stack([x * c, x * sn, z], axis=1)
        tangent = np.stack([np.sin(ang) * c, np.sin(ang) * sn, np.cos(ang)], axis=1)
        normal = np.stack([np.cos(ang) * c, np.cos(ang) * sn, -np.sin(ang)], axis=1)
        binormal = np.cross(tangent, normal)
        psi = np.linspace(0.0, 2.0 * np.pi, self.around, endpoint=False)
        ring = np.cos(psi)[None, :, None] * normal[:, None] + np.sin(psi)[None, :, None] * binormal[:, None]
        return (centre[:, None] + self.radius * ring).reshape(-1, 3) @ self.frame_R.T + self.frame_t
