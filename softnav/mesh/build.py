"""Parametric all-hexahedral mesh of an N-chamber fluidic actuator, plus its wrap faces.

Construction (pure, no files):

1. One cross-section sector of angle 2*pi/N, centred on chamber 0 at (pitch_radius, 0), is
   meshed with quadrilaterals by transfinite (Coons) interpolation of five blocks:
   the chamber wall ring (chamber inner -> outer radius, polar around the chamber centre),
   and four web blocks between the ring and the sector boundary: *outer* (facing the skin,
   ring angles -90..90 deg), *upper*/*lower* (facing the sector's radial lines, 90..135 deg)
   and *inner* (facing the axis, 135..225 deg, ending on the two radial lines through the
   axis point, which is therefore a node). The plug that closes each chamber in the tip
   cap is a rotated square with a ring of quads out to the chamber inner circle.
   The sector is mirror-symmetric about its own axis, so its two radial edges carry
   identical node distributions and rotated copies conform.
2. The sector is rotated by k*2*pi/N (k = 1..N-1) and coincident nodes are merged, which
   makes the mesh exactly N-fold symmetric (node k-sector = R_k @ node 0-sector, to round-off).
3. The section is extruded: ``axial_layers`` hexahedron layers along the chambers (plug
   quads left out: the chambers are open at the base) and ``cap_layers`` in the tip cap
   (plug quads included: the chambers are closed). Unused plug nodes are dropped.

The wrap (Kevlar strain wrapping): a tension-only hoop membrane. The paper winds each chamber
with a single Kevlar thread at its outer radius ro (pitch p = 1 mm) and models it "in the
transversal plane". On the mesh the wrap is the cylinder of the chamber wall's outer
circle from the clamped base to the cap: ``wrap_faces`` (8-node quadrilaterals, the outer
faces of the wall cells, ``chamber_segments * axial_layers`` per chamber) with
``wrap_density_mm`` = A_f / p (A_f = pi d_f^2 / 4), the thread's cross-section per unit
wrapped length. :func:`softnav.fem.kernels.hoop_fibres` turns them into hoop fibres at the
faces' quadrature points, each carrying N = E A_f e per thread. Why this is the helix, to
the order that matters:

* Hoop stiffness per unit length E A_f / p, everywhere on the cylinder (not only on node
  rings: the rings' chords, the discretisation before, left the wall free to bulge
  between the 8 corner nodes of a midside level; with every division doubled the ci tip
  moved 12.7 % at 10 kPa, against 0.37 % with the membrane, and 0.7 % with the wrap off:
  docs/model.md, History).
* Axial and shear stiffness. The real thread leads at a = atan(p / (2 pi ro)) = 2.3 deg
  (1 mm on 4 mm). Its strain is e_f = cos^2(a) e_tt + sin^2(a) e_zz + sin(a) cos(a) g_tz
  and a z-cut crosses it once, so its axial stiffness is E A_f sin^3(a) = 0.22 N per
  chamber (0.6 % of the silicone's 39 N axial EA, 0.8 % of its bending stiffness for the
  three chambers): negligible, and the hoop fibres set it to zero.
  What they leave out is the single helix's handedness: its shear term,
  E A_f sin(a) cos^2(a) = 137 N per unit g_tz, is stiff against the chamber wall
  (G x wall area ~ 1.4 N), so a real single-start winding twists its chamber by
  g_tz ~ -tan(a) e_zz = -0.04 e_zz under inflation. The paper's model wraps "in the
  transversal plane" (no lead), as here, and so is exactly mirror-symmetric; a
  counter-wound (two-start) wrap would be too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from softnav.config import Robot
from softnav.fem.solid import HEX20, element_gradients

#: cell part codes (cell data ``part`` in mesh.vtu)
PART_WEB, PART_WALL, PART_PLUG = 0, 1, 2
PART_NAMES = {PART_WEB: "web", PART_WALL: "chamber_wall", PART_PLUG: "cap_plug"}


@dataclass(frozen=True)
class Mesh:
    """Hex mesh with tagged regions and the wrap (robot frame: base z=0, axis +z, mm).

    points : (n, 3) float; hexes : (h, 20) int (VTK quadratic hexahedron, positive Jacobian);
    hex_part, hex_sector, hex_layer : (h,) int; wrap_faces : (w, 8) int (the wrap
    cylinders' 8-node quadrilaterals); wrap_chamber : (w,) int; wrap_density_mm : (w,)
    float (fibre cross-section per unit wrapped length, mm^2/mm); base_nodes, tip_nodes :
    (k,) int; pressure_faces : list of (f_k, 8) int, chamber k's wall faces, ordered so
    that the right-hand normal points out of the solid (into the fluid).
    """

    points: np.ndarray
    hexes: np.ndarray
    hex_part: np.ndarray
    hex_sector: np.ndarray
    hex_layer: np.ndarray
    wrap_faces: np.ndarray
    wrap_chamber: np.ndarray
    wrap_density_mm: np.ndarray
    base_nodes: np.ndarray
    tip_nodes: np.ndarray
    pressure_faces: list[np.ndarray]
    n_chambers: int
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- 2-D blocks
def _line(a, b, n):
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (1 - t) * np.asarray(a, float) + t * np.asarray(b, float)


def _arc(center, radius, phi0, phi1, n):
    phi = np.linspace(phi0, phi1, n + 1)
    return np.asarray(center, float) + radius * np.c_[np.cos(phi), np.sin(phi)]


def coons(bottom, top, left, right):
    """Transfinite interpolation of a quad patch.

    bottom, top : (m+1, 2) float, from left to right; left, right : (n+1, 2) float, from
    bottom to top. Returns (m+1, n+1, 2) grid points.
    """
    m, n = len(bottom) - 1, len(left) - 1
    s = np.linspace(0, 1, m + 1)[:, None, None]
    t = np.linspace(0, 1, n + 1)[None, :, None]
    B, T = bottom[:, None, :], top[:, None, :]
    L, R = left[None, :, :], right[None, :, :]
    c00, c10, c01, c11 = bottom[0], bottom[-1], top[0], top[-1]
    return (
        (1 - t) * B
        + t * T
        + (1 - s) * L
        + s * R
        - ((1 - s) * (1 - t) * c00 + s * (1 - t) * c10 + (1 - s) * t * c01 + s * t * c11)
    )


class _Section:
    """Collects 2-D points and quads of blocks, merging coincident points."""

    def __init__(self, scale: float):
        self.points: list[np.ndarray] = []
        self.quads: list[np.ndarray] = []
        self.part: list[int] = []
        self.plug: list[bool] = []
        self._tol = 1e-9 * scale
        self._index: dict[tuple[int, int], int] = {}

    def _id(self, p) -> int:
        key = (round(float(p[0]) / self._tol), round(float(p[1]) / self._tol))
        for dx in (0, -1, 1):
            for dy in (0, -1, 1):
                k = (key[0] + dx, key[1] + dy)
                if k in self._index:
                    return self._index[k]
        self._index[key] = len(self.points)
        self.points.append(np.asarray(p, float))
        return self._index[key]

    def add_grid(self, grid, part, plug=False):
        """8-node quads of a grid of (2m + 1, 2n + 1) points: corners at even (i, j), midsides
        where one index is odd (the (odd, odd) centres are not nodes). Returns the ids
        (-1 at the centres)."""
        ids = np.array(
            [
                [self._id(p) if (i % 2 == 0 or j % 2 == 0) else -1 for j, p in enumerate(row)]
                for i, row in enumerate(grid)
            ]
        )
        for i in range(0, ids.shape[0] - 2, 2):
            for j in range(0, ids.shape[1] - 2, 2):
                corners = [ids[i, j], ids[i + 2, j], ids[i + 2, j + 2], ids[i, j + 2]]
                mids = [ids[i + 1, j], ids[i + 2, j + 1], ids[i + 1, j + 2], ids[i, j + 1]]
                self.quads.append(np.array(corners + mids))
                self.part.append(part)
                self.plug.append(plug)
        return ids


def _sector(robot: Robot, k: int = 0):
    """Quads of sector ``k`` in its own frame (the nominal chamber centred on +x). Returns
    points, quads, part, plug flags, the chamber-inner-circle node ids (in angular order)
    and the outer-circle ids.

    Per-chamber deviations (``geometry.chambers``, :func:`softnav.config.chamber_layout`)
    move and resize the chamber ring, the plug and the web blocks' edges on the ring; the
    blocks' far edges (the sector's radial lines and outer arc, corners A, B, M1, M2) stay
    those of the nominal chamber, so neighbouring sectors of different chambers still
    share their node distribution and conform."""
    from softnav.config import chamber_layout

    g, d = robot.geometry, robot.divisions
    N, ns = g.n_chambers, d.chamber_segments
    rp_nominal, R = g.pitch_radius_mm, g.outer_radius_mm
    ri, ro, rp, angle = chamber_layout(g, k)
    dphi = angle - 2 * math.pi * k / N
    beta = math.pi / N
    c = np.array([rp * math.cos(dphi), rp * math.sin(dphi)])
    c_nominal = np.array([rp_nominal, 0.0])
    sec = _Section(R)
    # every curve is sampled at twice the element divisions: the odd samples are the
    # quadratic cells' midside nodes, on the true arcs of the bore, wrap and skin circles
    phi = 2 * math.pi * np.arange(2 * ns + 1) / (2 * ns) - math.pi  # ring node angles, from -180 deg
    # chamber wall ring: polar grid (tangential x radial)
    ring = np.stack(
        [c + r * np.c_[np.cos(phi), np.sin(phi)] for r in np.linspace(ri, ro, 2 * d.wall_layers + 1)],
        axis=1,
    )
    ring[-1] = ring[0]  # close the circle exactly
    ring_ids = sec.add_grid(ring, PART_WALL)
    inner_ids, outer_ids = ring_ids[:-1, 0], ring_ids[:-1, -1]
    # corner points on the sector boundary
    A, B = R * np.array([math.cos(-beta), math.sin(-beta)]), R * np.array([math.cos(beta), math.sin(beta)])
    # M2: where the ray from the chamber centre at 135 deg meets the radial line at +beta
    u = np.array([math.cos(0.75 * math.pi), math.sin(0.75 * math.pi)])
    e = np.array([math.cos(beta), math.sin(beta)])
    rho_t = np.linalg.solve(np.c_[e, -u], c_nominal)  # rho*e = c + t*u (nominal chamber)
    rho_m, t_m = rho_t
    if not (t_m > g.chamber_outer_radius_mm and 0 < rho_m < R):
        raise ValueError(f"geometry.pitch_radius_mm = {rp_nominal}: no room for the web between chamber and axis")
    M2, M1 = rho_m * e, rho_m * np.array([e[0], -e[1]])
    nr, q8 = 2 * d.web_layers, 2 * (ns // 8)
    circ = lambda a0, a1, n: _arc(c, ro, a0, a1, n)
    h = math.pi / 2
    # outer block: ring -90..90 deg  <->  outer arc A -> B
    blocks = [
        (circ(-h, h, 4 * q8), _arc((0, 0), R, -beta, beta, 4 * q8)),  # outer: faces the skin
        (circ(h, 1.5 * h, q8), _line(B, M2, q8)),  # upper: faces the radial line at +beta
        (circ(1.5 * h, 2.5 * h, 2 * q8), np.vstack([_line(M2, (0, 0), q8), _line((0, 0), M1, q8)[1:]])),
        (circ(2.5 * h, 3 * h, q8), _line(M1, A, q8)),  # lower: mirror of upper
    ]
    for bottom, top in blocks:
        left = _line(bottom[0], top[0], nr)
        right = _line(bottom[-1], top[-1], nr)
        sec.add_grid(coons(bottom, top, left, right), PART_WEB)
    # plug: rotated square (corners at 45+90k deg) and a ring out to the inner circle
    s = 0.45 * ri
    corner_angles = (-0.75 * math.pi, -0.25 * math.pi, 0.25 * math.pi, 0.75 * math.pi)
    corners = [c + s * np.array([math.cos(a), math.sin(a)]) for a in corner_angles]
    m = 2 * (ns // 4)
    sq = coons(
        _line(corners[0], corners[1], m),
        _line(corners[3], corners[2], m),
        _line(corners[0], corners[3], m),
        _line(corners[1], corners[2], m),
    )
    sec.add_grid(sq, PART_PLUG, plug=True)
    sq_edge = [sq[:, 0], sq[-1, :], sq[::-1, -1], sq[0, ::-1]]  # CCW perimeter, from corner 0
    for side in range(4):
        a0 = -0.75 * math.pi + side * h
        arc = _arc(c, ri, a0, a0 + h, m)
        left = _line(sq_edge[side][0], arc[0], 2 * d.core_layers)
        right = _line(sq_edge[side][-1], arc[-1], 2 * d.core_layers)
        sec.add_grid(coons(sq_edge[side], arc, left, right), PART_PLUG, plug=True)
    pts = np.array(sec.points)
    quads = np.array(sec.quads)
    # orient quads counter-clockwise
    a = pts[quads[:, :4]]
    area2 = np.sum(a[:, :, 0] * np.roll(a[:, :, 1], -1, 1) - np.roll(a[:, :, 0], -1, 1) * a[:, :, 1], axis=1)
    quads[area2 < 0] = quads[area2 < 0][:, _REVERSE_QUAD8]
    return pts, quads, np.array(sec.part), np.array(sec.plug), inner_ids, outer_ids


#: the node order of a quad8 traversed the other way round (corners 0 3 2 1, then the
#: midsides of edges 0-3, 3-2, 2-1, 1-0)
_REVERSE_QUAD8 = np.array([0, 3, 2, 1, 7, 6, 5, 4])


def _rot2(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _section(robot: Robot):
    """Full cross-section: sector rotated N times and merged."""
    N = robot.geometry.n_chambers
    # every sector the same (no per-chamber deviations): one sector, rotated copies
    sectors = [_sector(robot)] * N if robot.geometry.chambers is None else [_sector(robot, k) for k in range(N)]
    pts0, quads0, part0, plug0, inner0, outer0 = sectors[0]
    n0 = len(pts0)
    if any(len(s[0]) != n0 or not np.array_equal(s[1], quads0) for s in sectors):
        raise ValueError("geometry.chambers: the deviated sectors do not share one topology")
    all_pts = np.vstack([sectors[k][0] @ _rot2(2 * math.pi * k / N).T for k in range(N)])
    tol = 1e-9 * robot.geometry.outer_radius_mm
    from scipy.spatial import cKDTree

    tree = cKDTree(all_pts)
    pairs = tree.query_pairs(tol, output_type="ndarray")
    rep = np.arange(len(all_pts))
    for i, j in sorted(map(tuple, np.sort(pairs, axis=1))):  # union towards the smallest id
        ri, rj = rep[i], rep[j]
        while rep[ri] != ri:
            ri = rep[ri]
        while rep[rj] != rj:
            rj = rep[rj]
        rep[max(ri, rj)] = min(ri, rj)
    for i in range(len(rep)):
        while rep[rep[i]] != rep[i]:
            rep[i] = rep[rep[i]]
        rep[i] = rep[rep[i]]
    uniq, new = np.unique(rep, return_inverse=True)
    pts = all_pts[uniq]
    quads = np.vstack([new[quads0 + k * n0] for k in range(N)])
    sector = np.repeat(np.arange(N), len(quads0))
    inner = [new[inner0 + k * n0] for k in range(N)]
    outer = [new[outer0 + k * n0] for k in range(N)]
    return pts, quads, np.tile(part0, N), np.tile(plug0, N), sector, inner, outer


# ----------------------------------------------------------------------------- extrusion
def build_mesh(robot: Robot) -> Mesh:
    """Build the hex mesh and the wrap faces of ``robot`` (see the module docstring)."""
    g, d, w = robot.geometry, robot.divisions, robot.wrapping
    pts2, quads, part, plug, sector, inner, outer = _section(robot)
    na, nc = d.axial_layers, d.cap_layers
    zc = g.length_mm - g.tip_cap_mm
    # node levels at half the cell height: level 2j + 1 holds the vertical edges' midsides
    z = np.concatenate([np.linspace(0, zc, 2 * na + 1), np.linspace(zc, g.length_mm, 2 * nc + 1)[1:]])
    n2 = len(pts2)
    points = np.column_stack([np.tile(pts2, (len(z), 1)), np.repeat(z, n2)])
    node = lambda ids, level: ids + level * n2
    hex_list, hpart, hsec, hlayer = [], [], [], []
    for j in range(na + nc):
        sel = np.ones(len(quads), bool) if j >= na else ~plug
        q = quads[sel]
        lo, mid, hi = 2 * j, 2 * j + 1, 2 * j + 2
        # VTK quadratic hexahedron: corners bottom, top; edge midsides bottom, top, vertical
        hex_list.append(
            np.hstack(
                [node(q[:, :4], lo), node(q[:, :4], hi), node(q[:, 4:], lo), node(q[:, 4:], hi), node(q[:, :4], mid)]
            )
        )
        hpart.append(part[sel])
        hsec.append(sector[sel])
        hlayer.append(np.full(sel.sum(), j))
    hexes = np.vstack(hex_list)
    # chamber wall faces (8-node quads; outward normal of the solid points into the fluid)
    faces = []
    plug_q = quads[plug]
    for k in range(g.n_chambers):
        ids = inner[k]  # 2 ns nodes CCW around the chamber centre: corner, midside, corner, ...
        a, m = ids[0::2], ids[1::2]
        b = np.roll(a, -1)
        lat = []
        for j in range(na):
            lo, mid, hi = 2 * j, 2 * j + 1, 2 * j + 2
            # solid lies outside the circle: normal toward the centre for order (a, a', b', b)
            lat.append(
                np.c_[
                    node(a, lo),
                    node(a, hi),
                    node(b, hi),
                    node(b, lo),
                    node(a, mid),
                    node(m, hi),
                    node(b, mid),
                    node(m, lo),
                ]
            )
        plugk = plug_q[sector[plug] == k]
        cap = node(plugk, 2 * na)[:, _REVERSE_QUAD8]  # bottom of the plug, normal -z (into the chamber)
        faces.append(np.vstack([*lat, cap]))
    wraps = [
        w.model_copy(update={"wrap_pitch_mm": w.wrap_pitch_mm + g.chamber(k).wrap_pitch_mm})
        for k in range(g.n_chambers)
    ]
    wfaces, wch, wdens = _wrap(outer, n2, na, wraps)
    base = np.arange(n2)
    tip = node(np.arange(n2), 2 * (na + nc))
    mesh = _compact(points, hexes, wfaces, faces, base, tip)
    points, hexes, wfaces, faces, base, tip = mesh
    return Mesh(
        points=points,
        hexes=hexes,
        hex_part=np.concatenate(hpart),
        hex_sector=np.concatenate(hsec),
        hex_layer=np.concatenate(hlayer),
        wrap_faces=wfaces,
        wrap_chamber=wch,
        wrap_density_mm=wdens,
        base_nodes=base,
        tip_nodes=tip,
        pressure_faces=faces,
        n_chambers=g.n_chambers,
        info={
            "cap_z_mm": zc,
            "section_nodes": n2,
            "wrap_lead_deg": math.degrees(math.atan(w.wrap_pitch_mm / (2 * math.pi * g.chamber_outer_radius_mm))),
        },
    )


def _wrap(outer: list[np.ndarray], n2: int, na: int, w) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The wrap of every chamber: the 8-node quadrilaterals of its outer circle ``outer[k]``
    (2 ns section node ids, corner and midside nodes alternating) through the ``na``
    layers below the cap (node levels 2j, 2j + 1, 2j + 2 of n2 nodes each). ``w``: one
    Wrapping per chamber. Returns faces (f, 8) int (corners a, b at the bottom then top,
    then the midsides of edges 0-1, 1-2, 2-3, 3-0), chamber (f,) int and density (f,)
    float (A_f / p, mm^2/mm)."""
    node = lambda ids, level: ids + level * n2
    faces, chamber, density = [], [], []
    for k, (ids, wk) in enumerate(zip(outer, w)):
        a, m = ids[0::2], ids[1::2]
        b = np.roll(a, -1)
        for j in range(na):
            lo, mid, hi = 2 * j, 2 * j + 1, 2 * j + 2
            faces.append(
                np.c_[
                    node(a, lo),
                    node(b, lo),
                    node(b, hi),
                    node(a, hi),
                    node(m, lo),
                    node(b, mid),
                    node(m, hi),
                    node(a, mid),
                ]
            )
        n = na * len(a)
        chamber.append(np.full(n, k))
        density.append(np.full(n, math.pi * wk.fibre_diameter_mm**2 / 4 / wk.wrap_pitch_mm))
    return np.vstack(faces), np.concatenate(chamber), np.concatenate(density)


def _compact(points, hexes, wrap, faces, base, tip):
    """Drop nodes used by no element (the plug nodes below the cap) and renumber."""
    used = np.zeros(len(points), bool)
    used[hexes.ravel()] = True
    new = np.cumsum(used) - 1
    keep = lambda ids: new[ids[used[ids]]]
    return (
        points[used],
        new[hexes],
        new[wrap],
        [new[f] for f in faces],
        keep(base),
        keep(tip),
    )


# ----------------------------------------------------------------------------- quality
_CORNER_EDGES = np.array([[1, 3, 4], [2, 0, 5], [3, 1, 6], [0, 2, 7], [7, 5, 0], [4, 6, 1], [5, 7, 2], [6, 4, 3]])


def scaled_jacobian(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """Minimum corner scaled Jacobian of each hex's corner cell (1 for a cube, <= 0
    inverted). (h,) float."""
    x = points[hexes[:, :8]]  # (h, 8, 3)
    out = np.full(len(hexes), np.inf)
    for i, (a, b, cc) in enumerate(_CORNER_EDGES):
        e1, e2, e3 = x[:, a] - x[:, i], x[:, b] - x[:, i], x[:, cc] - x[:, i]
        det = np.einsum("ij,ij->i", np.cross(e1, e2), e3)
        norm = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(e3, axis=1)
        out = np.minimum(out, det / norm)
    return out


def hex_volumes(points: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """Volume of each 20-node hexahedron (its own 3 x 3 x 3 Gauss quadrature). (h,) float."""
    return element_gradients(points[hexes], HEX20)[1].sum(1)


def exact_volume(robot: Robot) -> float:
    """Volume of the exact geometry (cylinder minus N open chambers), mm^3."""
    from softnav.config import chamber_layout

    g = robot.geometry
    chambers = sum(math.pi * chamber_layout(g, k)[0] ** 2 for k in range(g.n_chambers))
    return math.pi * g.outer_radius_mm**2 * g.length_mm - chambers * (g.length_mm - g.tip_cap_mm)


def summary(mesh: Mesh, robot: Robot) -> dict:
    """Counts and quality figures of a mesh (JSON-able)."""
    sj = scaled_jacobian(mesh.points, mesh.hexes)
    vol = float(hex_volumes(mesh.points, mesh.hexes).sum())
    exact = exact_volume(robot)
    return {
        "nodes": len(mesh.points),
        "hexahedra": len(mesh.hexes),
        # the wrap: chamber_segments x axial_layers faces per chamber (paper: 3 x 8 x 17 = 408,
        # the paper's count of truss elements, whose rings the faces replace)
        "wrap_faces": len(mesh.wrap_faces),
        "pressure_faces_per_chamber": [len(f) for f in mesh.pressure_faces],
        "min_scaled_jacobian": float(sj.min()),
        "volume_mm3": vol,
        "exact_volume_mm3": exact,
        "volume_error": (vol - exact) / exact,
    }
