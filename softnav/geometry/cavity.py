"""Intracavity surfaces S: ray intersection (paper eq. 3), inside test, projection.

Two cavities share one interface (:class:`Cavity`):

* :class:`Sphere` -- analytic, exact to rounding;
* :class:`MeshCavity` -- a closed triangle mesh (trimesh), in millimetres.

The mesh kernels are plain numpy (Moller-Trumbore rays, generalised winding
number inside test, brute-force point-triangle projection), processed in
chunks of rays x faces so the memory stays bounded.  They need no spatial
index package (trimesh's own ray and proximity queries require ``rtree``);
cost is O(n_rays * n_faces), about 1 s for 3000 rays on a 5000-face mesh.

Conventions
-----------
A ray is ``origin + t * direction`` with ``t > 0``; directions need not be
unit length (they are normalised), but must not be zero.  Rays that miss
report ``hit = False`` and NaN points.  Whether a ray *starts* inside the
cavity is not checked by :meth:`first_hit`; ask :meth:`contains`.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, cast, runtime_checkable

import numpy as np

logger = logging.getLogger(__name__)

#: Smallest ray parameter counted as "in front of the origin" (mm).
T_MIN_MM = 1e-9
#: Barycentric slack so that rays through shared edges/vertices are not lost.
BARY_TOL = 1e-10
#: Upper bound on ray x face pairs evaluated at once by the mesh kernels.
CHUNK_PAIRS = 1 << 19


@dataclass(frozen=True)
class RayHits:
    """First intersections of a batch of rays with a surface.

    Attributes
    ----------
    points : (n, 3) float
        Intersection points, NaN where ``hit`` is False.
    hit : (n,) bool
        Whether the ray meets the surface at some ``t > 0``.
    distance : (n,) float
        Ray parameter ``t`` of the hit along the *unit* direction (mm), NaN on a miss.
    normal : (n, 3) float
        Outward unit surface normal at the hit, NaN on a miss.
    face : (n,) int
        Mesh triangle hit; -1 on a miss and for analytic surfaces.
    """

    points: np.ndarray
    hit: np.ndarray
    distance: np.ndarray
    normal: np.ndarray
    face: np.ndarray


@runtime_checkable
class Cavity(Protocol):
    """Interface shared by every intracavity surface."""

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First intersections of rays, origins and directions (n, 3); see :class:`RayHits`."""

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First intersection of each ray with S (paper eq. 3): (points (n, 3), hit (n,) bool)."""

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: the points (n, 3) inside the closed surface."""

    def closest_point(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) closest surface point of each point (n, 3)."""

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) outward unit normal at the closest surface point."""

    def describe(self) -> dict:
        """JSON-able description of the surface (what cavity hashes and files record)."""

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`describe`."""


# ----------------------------------------------------------------------------------------------
# input checks shared by both cavities


def as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Return ``points`` as a finite (n, 3) float array (a single (3,) point becomes (1, 3)).

    Raises
    ------
    ValueError
        If the shape is not (3,) or (n, 3), or a value is not finite.
    """
    arr = np.asarray(points, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3) or (3,), got {np.shape(points)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def as_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a ray batch and return (origins (n, 3), unit directions (n, 3)).

    A single origin may be broadcast against n directions and vice versa.
    """
    o = as_points(origins, "origins")
    d = as_points(directions, "directions")
    if o.shape[0] != d.shape[0]:
        if o.shape[0] == 1:
            o = np.broadcast_to(o, d.shape)
        elif d.shape[0] == 1:
            d = np.broadcast_to(d, o.shape)
        else:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must have the same length")
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm < 1e-12):
        raise ValueError("directions must be non-zero vectors")
    return o, d / norm[:, None]


def _chunks(n_rows: int, n_cols: int):
    """Yield slices over ``n_rows`` so that rows x n_cols stays below CHUNK_PAIRS."""
    step = max(1, CHUNK_PAIRS // max(n_cols, 1))
    for start in range(0, n_rows, step):
        yield slice(start, min(start + step, n_rows))


def _canonical_sha256(payload: bytes) -> str:
    return hashlib.sha256(payload).hexdigest()


# ----------------------------------------------------------------------------------------------
# sphere kernels


def ray_sphere_distance(origins: np.ndarray, unit_dirs: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Smallest ``t > T_MIN_MM`` with ``|o + t d - c| = r``, NaN if none.

    Parameters
    ----------
    origins : (n, 3) float
    unit_dirs : (n, 3) float
        Unit directions.
    center : (3,) float
    radius : float

    Returns
    -------
    t : (n,) float
    """
    oc = origins - center
    b = np.einsum("ij,ij->i", oc, unit_dirs)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        root = np.sqrt(disc)
    near, far = -b - root, -b + root
    t = np.where(near > T_MIN_MM, near, np.where(far > T_MIN_MM, far, np.nan))
    return np.where(disc >= 0.0, t, np.nan)


@dataclass(frozen=True)
class Sphere:
    """Spherical cavity ``|x - center| = radius`` (mm).

    Parameters
    ----------
    center_mm : (3,) float
    radius_mm : float
        Strictly positive.
    """

    center_mm: np.ndarray
    radius_mm: float

    def __post_init__(self) -> None:
        center = np.asarray(self.center_mm, dtype=float)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ValueError(f"center_mm must be a finite (3,) vector, got {self.center_mm!r}")
        radius = float(self.radius_mm)
        if not np.isfinite(radius) or radius <= 0.0:
            raise ValueError(f"radius_mm must be finite and > 0, got {self.radius_mm!r}")
        center.flags.writeable = False
        object.__setattr__(self, "center_mm", center)
        object.__setattr__(self, "radius_mm", radius)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First intersections of rays with the sphere; see :class:`RayHits`."""
        o, d = as_rays(origins, directions)
        t = ray_sphere_distance(o, d, self.center_mm, self.radius_mm)
        points = o + t[:, None] * d
        normal = (points - self.center_mm) / self.radius_mm
        face = np.full(t.shape, -1, dtype=np.int64)
        return RayHits(points=points, hit=np.isfinite(t), distance=t, normal=normal, face=face)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First intersection of each ray with S (paper eq. 3).

        Parameters
        ----------
        origins : (n, 3) float
        directions : (n, 3) float

        Returns
        -------
        points : (n, 3) float
            NaN where the ray misses.
        hit : (n,) bool
        """
        hits = self.intersect(origins, directions)
        return hits.points, hits.hit

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: ``|x - c| <= r`` (the closed ball)."""
        p = as_points(points)
        return np.linalg.norm(p - self.center_mm, axis=1) <= self.radius_mm

    def closest_point(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) radial projection onto S; the centre itself maps to ``c + r e_z``."""
        return self.center_mm + self.radius_mm * self.normal_at(points)

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) outward unit normal at the closest surface point (``e_z`` at the centre)."""
        v = as_points(points) - self.center_mm
        norm = np.linalg.norm(v, axis=1)
        degenerate = norm < 1e-12
        v[degenerate] = (0.0, 0.0, 1.0)
        norm[degenerate] = 1.0
        return v / norm[:, None]

    def describe(self) -> dict:
        """JSON-able description: ``{"type": "sphere", "center_mm": [...], "radius_mm": r}``."""
        return {"type": "sphere", "center_mm": [float(x) for x in self.center_mm], "radius_mm": self.radius_mm}

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON of :meth:`describe` (sorted keys, shortest float repr)."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return _canonical_sha256(text.encode("utf-8"))


# ----------------------------------------------------------------------------------------------
# triangle-mesh kernels (numpy, chunked)


def ray_triangle_first_hit(
    origins: np.ndarray, unit_dirs: np.ndarray, v0: np.ndarray, e1: np.ndarray, e2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ray-triangle hit with ``t > T_MIN_MM`` (Moller-Trumbore).

    Parameters
    ----------
    origins, unit_dirs : (n, 3) float
    v0, e1, e2 : (F, 3) float
        First vertex and edge vectors ``v1 - v0``, ``v2 - v0`` of each triangle.

    Returns
    -------
    t : (n,) float
        NaN on a miss.
    face : (n,) int
        Index of the triangle hit, -1 on a miss.
    """
    n = origins.shape[0]
    t_out = np.full(n, np.nan)
    face_out = np.full(n, -1, dtype=np.int64)
    for sl in _chunks(n, v0.shape[0]):
        o, d = origins[sl, None, :], unit_dirs[sl, None, :]
        pvec = np.cross(d, e2[None])
        det = np.einsum("nfk,fk->nf", pvec, e1)
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o - v0[None]
        u = np.einsum("nfk,nfk->nf", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None])
        v = np.einsum("nfk,nfk->nf", d, qvec) * inv
        t = np.einsum("nfk,fk->nf", qvec, e2) * inv
        ok &= (u >= -BARY_TOL) & (v >= -BARY_TOL) & (u + v <= 1.0 + BARY_TOL) & (t > T_MIN_MM)
        t = np.where(ok, t, np.inf)
        best = np.argmin(t, axis=1)
        t_best = t[np.arange(t.shape[0]), best]
        found = np.isfinite(t_best)
        t_out[sl] = np.where(found, t_best, np.nan)
        face_out[sl] = np.where(found, best, -1)
    return t_out, face_out


def winding_number(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed triangle surface around points.

    Van Oosterom-Strackee solid angles summed over faces, divided by 4 pi:
    1 inside an outward-oriented closed surface, 0 outside.

    Parameters
    ----------
    points : (n, 3) float
    triangles : (F, 3, 3) float

    Returns
    -------
    w : (n,) float
    """
    out = np.empty(points.shape[0])
    for sl in _chunks(points.shape[0], triangles.shape[0]):
        rel = triangles[None, :, :, :] - points[sl, None, None, :]
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("nfk,nfk->nf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("nfk,nfk->nf", a, b) * lc
            + np.einsum("nfk,nfk->nf", b, c) * la
            + np.einsum("nfk,nfk->nf", c, a) * lb
        )
        out[sl] = np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)
    return out


def _segment_closest(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Closest points to x (P, 3) on segments a-b (P, 3), pair by pair -> (P, 3)."""
    ab = b - a
    t = np.einsum("pk,pk->p", x - a, ab) / np.maximum(np.einsum("pk,pk->p", ab, ab), 1e-300)
    return a + np.clip(t, 0.0, 1.0)[:, None] * ab


def _closest_on_pairs(x: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each pair of a point x (P, 3) and a triangle tri (P, 3, 3): the closest point of
    the triangle (P, 3), which candidate gave it (P,) (0 the face, 1-3 its edges; the first
    of equal distances) and its distance (P,)."""
    v0, v1, v2 = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(v1 - v0, v2 - v0)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    height = np.einsum("pk,pk->p", x - v0, normal)
    plane = x - height[:, None] * normal
    inside = _inside_triangle(plane, v0, v1, v2)
    cands = [np.where(inside[:, None], plane, np.inf)]
    cands += [_segment_closest(x, a, b) for a, b in ((v0, v1), (v1, v2), (v2, v0))]
    stacked = np.stack(cands, axis=0)  # (4, P, 3)
    dist = np.linalg.norm(stacked - x[None], axis=-1)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    kind = np.argmin(dist, axis=0)
    rows = np.arange(len(x))
    return stacked[kind, rows], kind, dist[kind, rows]


def closest_point_on_triangles(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of a triangle soup to each point (exact).

    A triangle is examined only where its bounding ball (centroid c, radius r) can hold
    the nearest point: its distance is at least ``|x - c| - r``, and the nearest centroid
    (a point of its triangle) is at ``min |x - c|``. Of equal distances, the face before its
    edges and the lowest face index win (as a search of every pair would pick).

    Parameters
    ----------
    points : (n, 3) float
    triangles : (F, 3, 3) float

    Returns
    -------
    closest : (n, 3) float
    face : (n,) int
        Triangle on which the closest point lies.
    """
    n_faces = triangles.shape[0]
    centre = triangles.mean(axis=1)
    radius = np.linalg.norm(triangles - centre[:, None], axis=2).max(axis=1)
    closest = np.empty_like(points)
    face = np.empty(points.shape[0], dtype=np.int64)
    for sl in _chunks(points.shape[0], n_faces):
        x = points[sl]
        dc = np.linalg.norm(x[:, None, :] - centre[None], axis=2)  # (m, F)
        reach = dc.min(axis=1)
        # rounding slack on the bound: a triangle at the bound itself stays a candidate
        rows, f = np.nonzero(dc - radius <= reach[:, None] * (1.0 + 1e-12) + 1e-12)
        cp, kind, dist = _closest_on_pairs(x[rows], triangles[f])
        order = np.lexsort((kind * n_faces + f, dist, rows))  # per point: nearest, then face before edge, lowest f
        first = order[np.r_[True, rows[order][1:] != rows[order][:-1]]]
        closest[sl] = cp[first]
        face[sl] = f[first]
    return closest, face


def _inside_triangle(q: np.ndarray, v0: np.ndarray, v1: np.ndarray, v2: np.ndarray) -> np.ndarray:
    """(P,) whether in-plane points q (P, 3) lie in their triangles (v0, v1, v2 (P, 3) each;
    barycentric test)."""
    e1, e2 = v1 - v0, v2 - v0
    w = q - v0
    d11, d12, d22 = (np.einsum("pk,pk->p", a, b) for a, b in ((e1, e1), (e1, e2), (e2, e2)))
    w1, w2 = np.einsum("pk,pk->p", w, e1), np.einsum("pk,pk->p", w, e2)
    den = d11 * d22 - d12 * d12
    s = (d22 * w1 - d12 * w2) / den
    t = (d11 * w2 - d12 * w1) / den
    return (s >= 0.0) & (t >= 0.0) & (s + t <= 1.0)


class MeshCavity:
    """Closed triangle-mesh cavity (vertices in mm).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Must be watertight.  A mesh whose faces point inwards (negative
        volume) is inverted on a copy so that normals point outwards.

    Raises
    ------
    ValueError
        If ``mesh`` is not a Trimesh, is empty, or is not watertight.
    """

    def __init__(self, mesh) -> None:
        import trimesh

        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
        if len(mesh.faces) == 0:
            raise ValueError("mesh has no faces")
        if not mesh.is_watertight:
            raise ValueError("mesh cavity must be watertight (closed, manifold); repair it first")
        if mesh.volume < 0.0:
            mesh = mesh.copy()
            mesh.invert()
        self.mesh = mesh
        self.vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        self.triangles = self.vertices[self.faces]
        self._v0 = self.triangles[:, 0]
        self._e1 = self.triangles[:, 1] - self._v0
        self._e2 = self.triangles[:, 2] - self._v0
        normal = np.cross(self._e1, self._e2)
        self.face_normals = normal / np.linalg.norm(normal, axis=1, keepdims=True)

    @classmethod
    def from_file(cls, path: str | Path) -> "MeshCavity":
        """Load an STL/OBJ/PLY surface in mm with ``trimesh.load`` (merged into one mesh).

        Raises
        ------
        ValueError
            If the file does not exist or the surface is not watertight.
        """
        import trimesh

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"cavity mesh file not found: {path}")
        mesh = cast(trimesh.Trimesh, trimesh.load(path, force="mesh"))  # force="mesh" returns one Trimesh
        logger.debug("loaded cavity mesh %s: %d vertices, %d faces", path, len(mesh.vertices), len(mesh.faces))
        return cls(mesh)

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First intersections of rays with the mesh; see :class:`RayHits`."""
        o, d = as_rays(origins, directions)
        t, face = ray_triangle_first_hit(o, d, self._v0, self._e1, self._e2)
        hit = face >= 0
        normal = np.full_like(o, np.nan)
        normal[hit] = self.face_normals[face[hit]]
        return RayHits(points=o + t[:, None] * d, hit=hit, distance=t, normal=normal, face=face)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First intersection of each ray with S (paper eq. 3); see :meth:`Sphere.first_hit`."""
        hits = self.intersect(origins, directions)
        return hits.points, hits.hit

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: winding number > 1/2 (inside the closed surface)."""
        return winding_number(as_points(points), self.triangles) > 0.5

    def closest_point(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) closest point on the mesh surface."""
        return closest_point_on_triangles(as_points(points), self.triangles)[0]

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) outward normal of the face holding the closest surface point."""
        return self.face_normals[closest_point_on_triangles(as_points(points), self.triangles)[1]]

    def describe(self) -> dict:
        """JSON-able summary: counts, bounds, volume and the geometry hash."""
        return {
            "type": "mesh",
            "n_vertices": int(self.vertices.shape[0]),
            "n_faces": int(self.faces.shape[0]),
            "bounds_mm": self.vertices.min(axis=0).tolist() + self.vertices.max(axis=0).tolist(),
            "volume_mm3": float(self.mesh.volume),
            "sha256": self.sha256(),
        }

    def sha256(self) -> str:
        """SHA-256 of the little-endian float64 vertices and int64 faces."""
        payload = b"softnav-mesh-v1\0" + self.vertices.astype("<f8").tobytes() + self.faces.astype("<i8").tobytes()
        return _canonical_sha256(payload)


# ----------------------------------------------------------------------------------------------
# the robot at rest inside S


def rest_points(length_mm: float, radius_mm: float, n_around: int = 48) -> np.ndarray:
    """(n, 3) float: points of the robot at rest, the cylinder of ``radius_mm`` about the z
    axis from the base (z = 0) to the tip (z = ``length_mm``): rings on its side every
    ``radius_mm / 4`` or closer along z, and the two end faces (rim, half radius, centre)."""
    phi = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    zs = np.linspace(0.0, length_mm, max(2, int(np.ceil(4.0 * length_mm / radius_mm)) + 1))
    side = [np.column_stack([radius_mm * ring, np.full(n_around, z)]) for z in zs]
    faces = [np.column_stack([0.5 * radius_mm * ring, np.full(n_around, z)]) for z in (0.0, length_mm)]
    axis = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, length_mm]])
    return np.concatenate(side + faces + [axis])


def rest_clearance_mm(cavity: Cavity, length_mm: float, radius_mm: float) -> float:
    """The robot at rest's least distance (mm) from S over :func:`rest_points` (sampled: the
    true least distance of a curved S between samples may be smaller by the sag of S over a
    sample spacing); negative when a point lies outside the cavity (minus its distance)."""
    p = rest_points(length_mm, radius_mm)
    d = np.linalg.norm(cavity.closest_point(p) - p, axis=1)
    return float(np.min(np.where(np.asarray(cavity.contains(p), dtype=bool), d, -d)))


# ----------------------------------------------------------------------------------------------
# construction from the config section


def cavity_from_config(cfg_cavity, base_dir: str | Path | None = None) -> Sphere | MeshCavity:
    """The cavity S described by a :class:`softnav.config.Cavity` section.

    Parameters
    ----------
    cfg_cavity : softnav.config.Cavity
        ``shape`` "sphere" (``diameter_mm``, ``center_mm``) or "mesh" (``mesh_file``).
    base_dir : path, optional
        Folder a relative ``mesh_file`` is resolved against (the config file's folder);
        default the current directory.

    Returns
    -------
    Sphere or MeshCavity

    Raises
    ------
    softnav.errors.InputError
        If the mesh file is missing, unreadable or not a closed surface (the message
        names ``cavity.mesh_file`` and the path).
    """
    from softnav.errors import InputError

    if cfg_cavity.shape == "sphere":
        return Sphere(np.asarray(cfg_cavity.center_mm, dtype=float), 0.5 * float(cfg_cavity.diameter_mm))
    path = Path(cfg_cavity.mesh_file)
    if not path.is_absolute():
        path = Path(base_dir if base_dir is not None else ".") / path
    try:
        return MeshCavity.from_file(path)
    except ValueError as exc:
        raise InputError(f"cavity.mesh_file = {str(path)!r}: {exc}") from None
    except Exception as exc:  # trimesh raises many types on unparsable files
        raise InputError(f"cavity.mesh_file = {str(path)!r}: cannot read mesh ({type(exc).__name__}: {exc})") from None
