"""Movement mapping: the conformed template's deviations onto the user's own target (SPEC 3).

Every target vertex (of any mesh: triangles, quads, n-gons, or a point cloud) is projected
along its normal onto the conformed neutral template, in both directions, falling back to the
closest point when no hit is close enough. Its barycentric coordinates in the template triangle
it lands on form one row of a sparse matrix ``W (N_target, n_template)``, computed once; every
shape is then one sparse product ``W @ D``. :class:`MovementMap` holds ``W`` and what it was
made from, in the target's own vertex order.

Never across an opening. Near the mouth and each eye, the template triangles are labelled by
which lip or lid they belong to (the nearer side of the loop, geodesically on the template's own
neutral; where that is unclear, e.g. beyond the corners, the side of the lip or lid line). A
target vertex that lands in that zone is given a side from its own geometry: which lip or lid
region of the conformed template is nearer, and which one faces the way its own normal does
(where lips touch, the underside of the upper lip faces the top of the lower one), so a vertex
of the target's upper lip lands on the template's upper lip even where the lips touch and the
registration is off by a little. A vertex that projected onto the other side is projected again
onto its own side only. On a scan whose fused lips or lids were cut open (``target_sides``), a
rim vertex's side is known: it lands nowhere on the other side, which then also takes in the
triangles that move like the other side's loop under the shape that opens it
(``opening_motion``; near the mouth corners the geometry cannot tell the lips apart). That
motion also labels the template near the corners, where the lips touch: each vertex goes with
the lip it moves like, and the triangles that join the two lips there are left to neither, so a
target vertex takes one lip's motion, not half of each.

Coverage and falloff. A target vertex is on the face when it lands within ``max_distance`` of
the template (a fraction of the face size) with compatible normals and not beyond the
template's border; it follows the template fully. Beyond that, it follows its closest template
point with a weight that falls smoothly (``smoothstep``) from 1 to 0 over ``blend_distance``, so
the neck, ears and scalp blend out instead of tearing. Separate parts of the target that lie
mostly off the face (eyeballs, teeth, a tongue, inner mouth shells) stay still.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from faceapp.core.geometry import boundary_edge_flags, triangle_edges
from faceapp.core.types import BoolArray, FloatArray, IntArray, as_finite_points, as_triangles

#: a template vertex is on one lip/lid when the other one is this many times farther (geodesic)
SIDE_RATIO = 1.5
#: how a target vertex found its template point
LANDED_NONE, LANDED_RAY, LANDED_CLOSEST = 0, 1, 2


@dataclass(frozen=True)
class MappingOptions:
    """Settings of :func:`movement_map` (lengths are fractions of the face size).

    max_distance   : a projection or closest point farther than this is not on the face
    blend_distance : beyond ``max_distance``, the weight falls from 1 to 0 over this distance
    max_normal_angle : a normal-projection hit is used only when the target and template normals
        differ by at most this (degrees; the sign of a point cloud's normal is ignored)
    opening_zone   : target vertices closer than this fraction of an opening's width (corner to
        corner) to its loop are given a lip/lid side
    normal_bias    : weight of the normals in the lip/lid side decision: a target vertex facing
        like the nearest point of one lip (and unlike the other's) is given that lip even when it
        is up to this much (fraction of face size) nearer to the other one
    side_smoothing : the lip/lid side evidence is smoothed over the target's own connectivity
        over about this distance (fraction of face size; 0: no smoothing)
    follow_fraction : a separate part of the target follows the face only when at least this
        fraction of its vertices is on the face (the part with the most such vertices always does)
    """

    max_distance: float = 0.025
    blend_distance: float = 0.12
    max_normal_angle: float = 60.0
    opening_zone: float = 0.5
    normal_bias: float = 0.01
    follow_fraction: float = 0.5
    side_smoothing: float = 0.01

    def __post_init__(self):
        for name in ("max_distance", "blend_distance", "opening_zone"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value}")
        if not 0 < self.max_normal_angle <= 180:
            raise ValueError("max_normal_angle must be in (0, 180]")
        if not 0 <= self.follow_fraction <= 1:
            raise ValueError("follow_fraction must be in [0, 1]")


@dataclass(frozen=True, eq=False)
class MovementMap:
    """The sparse map from template deviations to target deviations, in target vertex order.

    weights     : (N, n) csr  row ``p``: barycentric weights of its template point times ``falloff``
    triangles   : (N,) int    template triangle each target vertex landed on (-1: far from the face)
    barycentric : (N, 3) float position in that triangle
    distances   : (N,) float  distance to that point (inf when far)
    landed      : (N,) int8   LANDED_RAY (normal projection), LANDED_CLOSEST, or LANDED_NONE
    on_face     : (N,) bool   within ``max_distance`` and inside the template's border
    falloff     : (N,) float  1 on the face, smoothly down to 0 outside it, 0 on still parts
    sides       : dict "mouth_upper", ... -> (k,) int target vertices given that lip/lid side
    face_size   : the length the options' fractions refer to
    template_triangles : (t, 3) int the template's triangles (``triangles`` index them)
    """

    weights: sp.csr_matrix
    triangles: IntArray
    barycentric: FloatArray
    distances: FloatArray
    landed: np.ndarray
    on_face: BoolArray
    falloff: FloatArray
    template_triangles: IntArray
    sides: dict = field(default_factory=dict)
    face_size: float = 1.0

    @property
    def n_template(self) -> int:
        return int(self.weights.shape[1])

    @property
    def n_target(self) -> int:
        return int(self.weights.shape[0])

    def apply(self, deviations, dtype=np.float64) -> FloatArray:
        """Target deviations of template deviations.

        deviations : (s, n, 3) or (n, 3) float on the template
        dtype      : of the result (float32 halves a big target's memory; each shape's product
                     runs in float64, so no (s, N, 3) float64 copy is ever made)
        returns    : (s, N, 3) or (N, 3) on the target, in its vertex order
        """
        d = np.asarray(deviations)
        single = d.ndim == 2
        if single:
            d = d[None]
        if d.ndim != 3 or d.shape[1:] != (self.n_template, 3):
            raise ValueError(f"deviations must have shape (s, {self.n_template}, 3), got {np.shape(deviations)}")
        rows, weights = self._moving_rows
        out = np.zeros((len(d), self.n_target, 3), dtype=dtype)
        for shape, deviation in enumerate(d):           # one product each: no transposed copies
            out[shape, rows] = weights @ np.asarray(deviation, dtype=np.float64)
        return out[0] if single else out

    @cached_property
    def _moving_rows(self) -> tuple[IntArray, sp.csr_matrix]:
        """The target vertices with any weight, and their rows of ``weights`` (the others stay
        still: on a 3M-vertex bust most of them; their zeros are never written)."""
        rows = np.flatnonzero(np.diff(self.weights.indptr) > 0)
        return rows, self.weights[rows]

    def take(self, index) -> "MovementMap":
        """The map for other target vertices, each one a copy of vertex ``index[p]`` of this map:
        ((N',) int; e.g. a welded mesh's map given back per original vertex)."""
        index = np.asarray(index, dtype=np.int64)
        sides = {name: np.flatnonzero(np.isin(index, ids)) for name, ids in self.sides.items()}
        return MovementMap(self.weights[index], self.triangles[index], self.barycentric[index],
                           self.distances[index], self.landed[index], self.on_face[index], self.falloff[index],
                           self.template_triangles, sides, self.face_size)

    def carry(self, attributes, fill=np.nan) -> FloatArray:
        """Per-vertex template attributes (colours, UVs) interpolated at every target vertex.

        No falloff: a target vertex gets the value at its template point (projection or closest);
        vertices far from the face (``landed == LANDED_NONE``) get ``fill``.
        attributes : (n, k) float
        returns    : (N, k) float
        """
        a = np.asarray(attributes, dtype=np.float64)
        if a.ndim != 2 or len(a) != self.n_template:
            raise ValueError(f"attributes must have shape ({self.n_template}, k), got {a.shape}")
        out = np.full((self.n_target, a.shape[1]), fill, dtype=np.float64)
        ok = self.triangles >= 0
        corners = self.template_triangles[self.triangles[ok]]
        out[ok] = np.einsum("mk,mkc->mc", self.barycentric[ok], a[corners])
        return out


# ---------------------------------------------------------------------------------------------
# geometry helpers


def _unit(v: FloatArray) -> FloatArray:
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(length > 0, length, 1.0)


def smoothstep_falloff(distance, start: float, width: float) -> FloatArray:
    """(m,) float: 1 up to ``start``, then ``1 - smoothstep`` down to 0 at ``start + width``."""
    t = np.clip((np.asarray(distance, dtype=np.float64) - start) / width, 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def _barycentric(corners: FloatArray, points: FloatArray) -> FloatArray:
    """(m, 3) float barycentric coordinates of points (m, 3) in triangles (m, 3, 3), clipped inside."""
    import trimesh

    bary = np.nan_to_num(trimesh.triangles.points_to_barycentric(corners, points))
    bary = np.clip(bary, 0.0, None)
    total = bary.sum(axis=1, keepdims=True)
    return np.where(total > 0, bary / np.where(total > 0, total, 1.0), 1.0 / 3.0)


def closest_points_on_triangles(points, corners) -> tuple[FloatArray, FloatArray]:
    """Closest point of every point on its triangle, and the squared distance
    (:func:`faceapp.core.correspondence.closest_barycentric` over many point-triangle pairs).

    points  : (..., 3) float
    corners : (..., 3, 3) float triangle corners
    returns : ((..., 3) float closest points, (...) float squared distances)
    """
    from faceapp.core.correspondence import closest_barycentric

    p = np.asarray(points, dtype=np.float64)
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 3, 3)
    flat = p.reshape(-1, 3)
    bary = closest_barycentric(c[:, 0], c[:, 1] - c[:, 0], c[:, 2] - c[:, 0], flat)
    best = np.einsum("mk,mkd->md", bary, c)
    squared = np.einsum("md,md->m", best - flat, best - flat)
    return best.reshape(p.shape), squared.reshape(p.shape[:-1])


@dataclass
class _Landing:
    triangles: IntArray       # (m,) template triangle, -1 none
    barycentric: FloatArray   # (m, 3)
    distances: FloatArray     # (m,)
    landed: np.ndarray        # (m,) LANDED_*
    on_border: BoolArray      # (m,) closest point on the template's boundary
    cos: FloatArray           # (m,) target normal . template triangle normal


class _TemplateSurface:
    """Ray and closest-point queries on (a subset of) the conformed template's triangles.

    Closest points are exact projections onto the triangles around the few nearest template
    vertices (a k-d tree of vertices, not of dense samples: queries from inside a cavity, e.g.
    an eye socket, stay fast). ``border_edges`` (t, 3) bool marks the full template's boundary
    edges (edge k joins corners k and k+1), so a subset's cut is not taken for the border.
    """

    def __init__(self, vertices, triangles, subset=None, border_edges=None, nearest: int = 3):
        import trimesh
        from scipy.spatial import cKDTree

        self.vertices = vertices
        self.subset = np.arange(len(triangles)) if subset is None else np.asarray(subset, dtype=np.int64)
        tris = np.asarray(triangles)[self.subset]
        self.tris = tris
        self.mesh = trimesh.Trimesh(vertices, tris, process=False, validate=False)
        self.normals = _unit(np.cross(vertices[tris[:, 1]] - vertices[tris[:, 0]],
                                      vertices[tris[:, 2]] - vertices[tris[:, 0]]))
        if border_edges is None:
            border_edges = boundary_edge_flags(triangles)
        self.border_edges = np.asarray(border_edges)[self.subset]
        self.border_vertex = np.zeros(len(vertices), bool)
        for k in range(3):
            self.border_vertex[tris[self.border_edges[:, k], k]] = True
            self.border_vertex[tris[self.border_edges[:, k], (k + 1) % 3]] = True
        self.used = np.unique(tris)
        self.tree = cKDTree(vertices[self.used])
        self.nearest = min(nearest, len(self.used))
        # vertex -> incident local triangles, padded to the largest valence
        t = len(tris)
        incidence = sp.csr_matrix((np.ones(3 * t), (tris.ravel(), np.repeat(np.arange(t), 3))),
                                  shape=(len(vertices), t))
        valence = np.diff(incidence.indptr)
        width = int(valence.max())
        first = incidence.indices[np.minimum(incidence.indptr[:-1], max(len(incidence.indices) - 1, 0))]
        ring = np.repeat(first[:, None], width, axis=1)
        for k in range(1, width):
            has = valence > k
            ring[has, k] = incidence.indices[incidence.indptr[:-1][has] + k]
        self.ring = ring

    def closest(self, points, exact_within: float = np.inf):
        """Closest points: ((m,) local triangle, (m, 3) barycentric, (m,) distance, (m,) on the border).

        Points farther than ``exact_within`` from every template vertex only search the 1-ring
        of their nearest vertex (they are off the face; only a smooth weight needs the distance).
        """
        m = len(points)
        tri = np.zeros(m, np.int64)
        bary = np.zeros((m, 3))
        dist = np.zeros(m)
        distance, near = self.tree.query(points, k=self.nearest)
        distance, near = distance.reshape(m, -1), self.used[np.asarray(near).reshape(m, -1)]
        far = distance[:, 0] > exact_within
        for rows, ring_vertices in ((np.flatnonzero(~far), near), (np.flatnonzero(far), near[:, :1])):
            if len(rows) == 0:
                continue
            candidates = self.ring[ring_vertices[rows]].reshape(len(rows), -1)          # (k, c)
            c = candidates.shape[1]
            corners = self.vertices[self.tris[candidates]]                              # (k, c, 3, 3)
            projected, squared = closest_points_on_triangles(np.repeat(points[rows, None], c, axis=1), corners)
            best = np.argmin(squared, axis=1)
            pick = np.arange(len(rows))
            tri[rows] = candidates[pick, best]
            bary[rows] = _barycentric(self.vertices[self.tris[tri[rows]]], projected[pick, best])
            dist[rows] = np.sqrt(squared[pick, best])
        zero = bary <= 1e-6
        # on edge k (corners k, k+1) when the opposite coordinate (k+2) vanishes
        on_border = (zero[:, [2, 0, 1]] & self.border_edges[tri]).any(axis=1)
        on_border |= ((bary >= 1 - 1e-6) & self.border_vertex[self.tris[tri]]).any(axis=1)
        return tri, bary, dist, on_border

    def rays(self, points, normals, max_distance: float, min_cos: float, unsigned: bool):
        """Nearest compatible hit along +normal or -normal within ``max_distance``.

        returns (m,) local triangle (-1 none), (m,) distance, (m, 3) hit point, (m,) cos
        """
        m = len(points)
        tri = np.full(m, -1, np.int64)
        dist = np.full(m, np.inf)
        where = np.zeros((m, 3))
        cos_out = np.zeros(m)
        eps = 1e-6 * max_distance
        for sign in (1.0, -1.0):
            direction = sign * normals
            locations, ray, hit = self.mesh.ray.intersects_location(points - eps * direction, direction,
                                                                    multiple_hits=False)
            if len(ray) == 0:
                continue
            d = np.linalg.norm(locations - points[ray], axis=1)
            cos = np.einsum("ij,ij->i", normals[ray], self.normals[hit])
            good = (d <= max_distance) & ((np.abs(cos) if unsigned else cos) >= min_cos) & (d < dist[ray])
            ray, hit = ray[good], hit[good]
            tri[ray], dist[ray], where[ray], cos_out[ray] = hit, d[good], locations[good], cos[good]
        return tri, dist, where, cos_out

    def land(self, points, normals, max_distance: float, min_cos: float, unsigned: bool, rays=None,
             exact_within: float = np.inf) -> _Landing:
        """Project along ``normals`` (both ways), else the closest point (full-template triangle ids).

        rays : the result of :meth:`rays` for these points when already cast
        """
        m = len(points)
        tri, dist, where, cos = rays if rays is not None else self.rays(points, normals, max_distance, min_cos, unsigned)
        tri, dist, cos = tri.copy(), dist.copy(), cos.copy()
        landed = np.where(tri >= 0, LANDED_RAY, LANDED_NONE).astype(np.int8)
        bary = np.zeros((m, 3))
        got = tri >= 0
        if got.any():
            bary[got] = _barycentric(self.vertices[self.mesh.faces[tri[got]]], where[got])
        on_border = np.zeros(m, bool)
        missing = np.flatnonzero(~got)
        if len(missing):
            tri[missing], bary[missing], dist[missing], on_border[missing] = self.closest(points[missing], exact_within)
            landed[missing] = LANDED_CLOSEST
            cos[missing] = np.einsum("ij,ij->i", normals[missing], self.normals[tri[missing]])
        return _Landing(self.subset[tri], bary, dist, landed, on_border, cos)


def _edge_graph(vertices, triangles):
    """(n, n) csr: the template's edges weighted by their length."""
    pairs = triangle_edges(triangles)
    length = np.linalg.norm(vertices[pairs[:, 0]] - vertices[pairs[:, 1]], axis=1)
    n = len(vertices)
    return sp.csr_matrix((length, (pairs[:, 0], pairs[:, 1])), shape=(n, n))


def _opening_width(vertices, opening_sides, opening) -> float:
    """Corner-to-corner width of an opening (its upper side runs from corner to corner)."""
    upper = opening_sides[f"{opening}_upper"]
    return float(np.linalg.norm(vertices[upper[0]] - vertices[upper[-1]]))


def opening_regions(vertices, triangles, opening_sides: dict, zone: float, ratio: float = SIDE_RATIO,
                    motion: dict | None = None) -> dict:
    """Template triangles of each lip and lid: {"mouth_upper": (k,) int, ...}.

    A vertex belongs to a side when it is clearly (``ratio`` times) geodesically nearer to that
    side of the loop than to the other, within ``zone`` times the opening's width; a triangle
    when two of its corners do. Beyond the corners (and on the outer lips, far from a loop that
    lies deep in the mouth) both sides can be about equally near: with the default
    :data:`SIDE_RATIO` that skin belongs to neither lip or lid; ``ratio=1`` splits the whole
    neighbourhood into an upper and a lower half, where it is unclear by how the vertex moves
    under the shape that opens the opening (``motion``: it moves like the nearer loop vertex of
    one side more than like the other's: near the mouth corners the lower lip goes with the jaw)
    or, without it, by the plane through the corners that holds the face's forward direction (the
    lip or lid line continued).
    vertices      : (n, 3) float the conformed template
    triangles     : (t, 3) int
    opening_sides : {"<opening>_upper": (k,) int, "<opening>_lower": (k,) int} loop vertices,
                    corner to corner (the corners belong to both sides)
    motion        : {opening: (n, 3) float} the deviation of the shape that opens it (jawOpen, a
                    blink; :func:`faceapp.pipeline.transfer.opening_motion`), or None
    """
    from scipy.sparse.csgraph import dijkstra

    from faceapp.core.geometry import vertex_normals

    f = np.asarray(triangles)
    graph = _edge_graph(vertices, f)
    normals = vertex_normals(vertices, f)
    out = {}
    for opening in sorted({name.rsplit("_", 1)[0] for name in opening_sides}):
        upper = np.asarray(opening_sides.get(f"{opening}_upper", []), dtype=np.int64)
        lower = np.asarray(opening_sides.get(f"{opening}_lower", []), dtype=np.int64)
        if len(upper) < 3 or len(lower) < 3:
            continue
        corners = np.intersect1d(upper, lower)
        width = _opening_width(vertices, opening_sides, opening)
        up = dijkstra(graph, directed=False, indices=np.setdiff1d(upper, corners), min_only=True)
        low = dijkstra(graph, directed=False, indices=np.setdiff1d(lower, corners), min_only=True)
        radius = zone * width
        start, end = vertices[upper[0]], vertices[upper[-1]]
        axis = (end - start) / max(width, 1e-300)
        rise = vertices[upper].mean(axis=0) - vertices[lower].mean(axis=0)
        loop_normals = normals[np.union1d(upper, lower)].sum(axis=0)
        forward = loop_normals - (loop_normals @ axis) * axis
        across = np.cross(forward, axis)
        across *= np.sign(across @ rise) / max(float(np.linalg.norm(across)), 1e-300)
        above = (vertices - 0.5 * (start + end)) @ across > 0
        near = np.minimum(up, low) <= radius
        if motion is not None and opening in motion:
            above = _moves_like_upper(vertices, motion[opening], upper, lower, corners, near, above)
        clear_up = (SIDE_RATIO * up < low) & (up <= radius)
        clear_low = (SIDE_RATIO * low < up) & (low <= radius)
        for side, mine, other, clear, geometric in (("upper", up, low, clear_up, above),
                                                     ("lower", low, up, clear_low, ~above)):
            if ratio <= 1.0:
                member = clear | (near & ~clear_up & ~clear_low & geometric)
            else:
                member = (ratio * mine < other) & (mine <= radius)
            out[f"{opening}_{side}"] = np.flatnonzero(member[f].sum(axis=1) >= 2)
    return out


def _motion_gaps(shape, motion, points, moved, loops) -> list[FloatArray]:
    """For each loop ((k,) int template vertices), (m,) float: how far the motion ``moved`` (m, 3)
    of ``points`` (m, 3) is from that of the loop vertex nearest each point (``motion`` (n, 3)
    on the template ``shape``)."""
    from scipy.spatial import cKDTree

    gaps = []
    for loop in loops:
        loop = np.asarray(loop, dtype=np.int64)
        _, nearest = cKDTree(shape[loop]).query(points)
        gaps.append(np.linalg.norm(moved - motion[loop[nearest]], axis=1))
    return gaps


def _moves_like_upper(vertices, motion, upper, lower, corners, near, above) -> BoolArray:
    """(n,) bool ``above`` with the ``near`` vertices decided by their motion (n, 3): each moves
    more like its spatially nearest upper loop vertex than like its nearest lower one."""
    d = np.asarray(motion, dtype=np.float64)
    ids = np.flatnonzero(near)
    up, low = _motion_gaps(vertices, d, vertices[ids], d[ids],
                           (np.setdiff1d(upper, corners), np.setdiff1d(lower, corners)))
    out = above.copy()
    out[ids] = up < low
    return out


# ---------------------------------------------------------------------------------------------
# the map


def movement_map(target_vertices, conformed, triangles, *, target_normals=None, target_components=None,
                 target_edges=None, opening_sides: dict | None = None, template_neutral=None,
                 face_size: float | None = None, options: MappingOptions | None = None,
                 unsigned_normals: bool = False, target_sides: dict | None = None,
                 opening_motion: dict | None = None) -> MovementMap:
    """The sparse movement map from the conformed template to every target vertex.

    target_vertices   : (N, 3) float the user's target, in its own order and units
    conformed         : (n, 3) float the conformed neutral template (registration result)
    triangles         : (t, 3) int   the template's triangles (normals pointing out of the face)
    target_normals    : (N, 3) float unit target normals (a mesh's vertex normals, a cloud's PCA
                        normals); estimated from the points when None
    target_components : (N,) int connected part of every target vertex, or None (one part)
    target_edges      : (e, 2) int the target's edges (its own connectivity), or None: nearest
                        neighbours stand in (point clouds)
    opening_sides     : the template's ``opening_sides`` (lip/lid loop vertices), or None
    template_neutral  : (n, 3) float the template's own (source) neutral: which lip or lid each
                        template triangle belongs to is measured on it (a registration may crumple
                        the inner lips of the conformed template); default ``conformed``
    face_size         : the length the options refer to (the landmark bounding-box diagonal);
                        default: the conformed template's landmark-free bounding-box diagonal
    unsigned_normals  : ignore the sign of ``target_normals`` (point clouds)
    target_sides      : {"mouth_upper": (k,) int, ...} target vertices whose lip/lid side is known
                        from the target's own structure (a cut opening: the polygons on each side
                        of the cut); they get that side whatever the geometry says
    opening_motion    : {"mouth": (n, 3) float, ...} the template's deviation of a shape that moves
                        one side of the opening far more than the other (jawOpen, a blink). On a
                        mesh target, for an opening the motion opens (the mouth, :func:`_opens`),
                        it tells the template's two lips apart where they touch: the skin that
                        is about as near to either loop (near the corners) goes with the side it
                        moves like, and the triangles that join the lips deep in a corner
                        (:func:`_torn_triangles`) are neither's, so no target vertex takes a
                        blend of both lips. A vertex with a ``target_sides`` side does not land
                        where the template moves like the other side's loop.
    """
    options = options or MappingOptions()
    p = as_finite_points(target_vertices, "target_vertices")
    q = as_finite_points(conformed, "conformed")
    f = as_triangles(triangles, len(q), "triangles")
    if len(f) == 0:
        raise ValueError("triangles is empty")
    n_target = len(p)
    if face_size is None:
        face_size = float(np.linalg.norm(q.max(axis=0) - q.min(axis=0)))
    if not (np.isfinite(face_size) and face_size > 0):
        raise ValueError(f"face_size must be positive, got {face_size}")
    if target_normals is None:
        from faceapp.core.geometry import point_cloud_normals

        normals = point_cloud_normals(p)
        unsigned_normals = True
    else:
        normals = _unit(as_finite_points(target_normals, "target_normals"))
        if len(normals) != n_target:
            raise ValueError("target_normals must have one row per target vertex")
    components = np.zeros(n_target, np.int64) if target_components is None else np.asarray(target_components, np.int64)
    if components.shape != (n_target,):
        raise ValueError("target_components must have one entry per target vertex")

    max_d = options.max_distance * face_size
    blend = options.blend_distance * face_size
    min_cos = float(np.cos(np.radians(options.max_normal_angle)))

    # only vertices within reach of the template are queried at all
    from scipy.spatial import cKDTree

    edge = q[f[:, [1, 2, 0]]] - q[f]
    longest_edge = float(np.sqrt(np.einsum("tkd,tkd->tk", edge, edge).max()))
    reach = max_d + blend + longest_edge
    near_vertex, _ = cKDTree(q).query(p, k=1, distance_upper_bound=reach)
    candidates = np.flatnonzero(np.isfinite(near_vertex))

    surface = _TemplateSurface(q, f)
    normals = normals.copy()
    # one unsigned ray pass orients the target's normals like the template's (a mesh wound
    # inside-out as a whole, a cloud's unsigned normals per point); signed from then on
    pts, nrm = p[candidates], normals[candidates]
    hit, hit_dist, hit_where, hit_cos = surface.rays(pts, nrm, max_d, min_cos, True)
    ray = hit >= 0
    if unsigned_normals:
        flip = ray & (hit_cos < 0)
    else:
        flip = np.full(len(candidates), ray.any() and hit_cos[ray].mean() < 0)
    nrm[flip] = -nrm[flip]
    hit_cos[flip] = -hit_cos[flip]
    normals[candidates] = nrm
    # hits facing the wrong way are cast again with signed normals
    again = np.flatnonzero(ray & (hit_cos < min_cos))
    if len(again):
        retry = surface.rays(pts[again], nrm[again], max_d, min_cos, False)
        for array, value in zip((hit, hit_dist, hit_where, hit_cos), retry):
            array[again] = value
    landing = surface.land(pts, nrm, max_d, min_cos, False, rays=(hit, hit_dist, hit_where, hit_cos),
                           exact_within=max_d + longest_edge)
    tri = np.full(n_target, -1, np.int64)
    bary = np.zeros((n_target, 3))
    dist = np.full(n_target, np.inf)
    landed = np.zeros(n_target, np.int8)
    border = np.zeros(n_target, bool)
    cos = np.zeros(n_target)

    def store(ids, land: _Landing):
        tri[ids], bary[ids], dist[ids] = land.triangles, land.barycentric, land.distances
        landed[ids], border[ids], cos[ids] = land.landed, land.on_border, land.cos

    store(candidates, landing)

    # lips and lids: each target vertex near an opening lands on its own side
    sides, torn = {}, {}
    if opening_sides:
        # each opening's neighbourhood split into an upper and a lower half, on the template itself
        shape = q if template_neutral is None else as_finite_points(template_neutral, "template_neutral")
        if shape.shape != q.shape:
            raise ValueError("template_neutral must have the shape of conformed")
        # on a mesh, where the lips touch, the template's lips are told apart by how they move
        # when the mouth opens (a cloud's points near the contact are too noisy to take one lip
        # or the other, and under a blink the lids meet at the eye's corners: both blend)
        motion = None
        if opening_motion and target_edges is not None:
            motion = {opening: m for opening, m in opening_motion.items()
                      if _opens(shape, np.asarray(m, dtype=np.float64), np.asarray(opening_sides[f"{opening}_upper"]),
                                np.asarray(opening_sides[f"{opening}_lower"]))} or None
        regions = opening_regions(shape, f, opening_sides, options.opening_zone, ratio=1.0, motion=motion)
        # triangles joining the two lips where they touch (deep in a mouth corner) are neither's
        torn = _torn_triangles(shape, f, opening_sides, regions, motion) if motion else {}
        none = np.zeros(0, np.int64)
        sides = _assign_sides(p, normals, tri, q, f, surface.border_edges, opening_sides, regions, options,
                              face_size, target_edges, target_sides)
        # a vertex whose side the target's structure fixes must not land anywhere on the other
        # lip or lid, not only on its half next to the loop: the other side of twice the zone
        wide = (opening_regions(shape, f, opening_sides, 2.0 * options.opening_zone, ratio=1.0, motion=motion)
                if target_sides else regions)
        if target_sides and opening_motion:
            # and where the template moves like one side's loop, it is that side's, whatever the geometry
            moving = _moving_like(shape, f, opening_sides, wide, opening_motion)
            widened = {}
            for name, tris in wide.items():     # the triangles a vertex of the *other* side avoids
                moves_like_other = moving.get(_other_side(name), none)
                widened[name] = np.setdiff1d(np.union1d(tris, moving.get(name, none)), moves_like_other)
            wide = widened
        centroids = q[f].mean(axis=1)
        for name, members in sides.items():
            opening = name.rsplit("_", 1)[0]
            other_name = _other_side(name)
            if other_name not in regions or len(members) == 0:
                continue
            known = np.isin(members, np.asarray((target_sides or {}).get(name, []), dtype=np.int64))
            loop = np.union1d(opening_sides[f"{opening}_upper"], opening_sides[f"{opening}_lower"])
            radius = 2.0 * options.opening_zone * _opening_width(q, opening_sides, opening)
            near, _ = cKDTree(q[loop]).query(centroids, k=1, distance_upper_bound=radius)
            joining = torn.get(opening, none)
            for group, other, fixed in ((members[~known], regions[other_name], False),
                                        (members[known], wide[other_name], True)):
                # a vertex on a triangle joining the lips lands again too; one that lies on a
                # template vertex keeps it (its motion is that vertex's) unless its side is known
                other = np.union1d(other, joining)
                wrong = group[np.isin(tri[group], other) & (fixed | (bary[group].max(axis=1) < 1.0 - 1e-9))]
                if len(wrong) == 0:
                    continue
                # land again on this opening's neighbourhood without the other lip or lid
                allowed = np.setdiff1d(np.flatnonzero(np.isfinite(near)), other)
                again = _TemplateSurface(q, f, allowed, surface.border_edges)
                store(wrong, again.land(p[wrong], normals[wrong], max_d, min_cos, False))

    compatible = cos >= min_cos
    on_face = (landed > 0) & (dist <= max_d) & ~border & compatible
    if target_sides:
        # a vertex whose side the target's structure fixes (a cut rim) follows that lip or lid fully
        # even a little beyond max_distance (a fused lip's rim row can lie that far from its side)
        forced = np.zeros(n_target, bool)
        for name, ids in target_sides.items():
            ids = np.asarray(ids, dtype=np.int64)
            forced[ids[np.isin(ids, sides.get(name, np.zeros(0, np.int64)))]] = True
        on_face |= forced & (landed > 0) & ~border & (dist <= 2.0 * max_d)
    falloff = np.where(landed > 0, smoothstep_falloff(dist, max_d, blend), 0.0)
    falloff[on_face] = 1.0
    # separate parts mostly off the face (eyeballs, teeth) stay still
    falloff[_still_parts(components, on_face, options.follow_fraction)] = 0.0

    rows = np.repeat(np.arange(n_target), 3)
    cols = f[np.maximum(tri, 0)].ravel()
    vals = (bary * falloff[:, None]).ravel()
    keep = vals != 0
    weights = sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n_target, len(q)))
    return MovementMap(weights, tri, bary, dist, landed, on_face, falloff, f, sides, float(face_size))


def _other_side(name: str) -> str:
    """The other side of an opening's side: "mouth_upper" <-> "mouth_lower"."""
    opening, side = name.rsplit("_", 1)
    return f"{opening}_{'lower' if side == 'upper' else 'upper'}"


#: :func:`_torn_triangles`: a triangle whose corners' motions differ by more than this fraction of
#: the opening loop's largest motion, one corner moving like each side's loop, joins the two sides
TORN_SPREAD = 0.25


def _torn_triangles(shape, f, opening_sides, regions, opening_motion, clear: float = 0.5) -> dict:
    """{opening: (k,) int the triangles of its ``regions`` that join the two sides}.

    Where the lips touch beyond the loop's corners, the template's triangles span from one lip
    to the other. Under the shape that opens the opening (``opening_motion[opening]`` (n, 3))
    such a triangle tears: one corner moves like the nearest upper loop vertex (``clear`` times
    nearer than like the lower), another like the lower, and they differ by more than
    :data:`TORN_SPREAD` of the loop's largest motion. A target vertex landing there would take a
    blend of both lips."""
    out = {}
    for opening, motion in opening_motion.items():
        up_name, low_name = f"{opening}_upper", f"{opening}_lower"
        if up_name not in regions or low_name not in regions:
            continue
        d = np.asarray(motion, dtype=np.float64)
        upper = np.asarray(opening_sides[up_name], dtype=np.int64)
        lower = np.asarray(opening_sides[low_name], dtype=np.int64)
        zone = np.union1d(regions[up_name], regions[low_name])
        corners = f[zone]                                                     # (z, 3)
        ids = np.unique(corners)
        up, low = _motion_gaps(shape, d, shape[ids], d[ids], (upper, lower))
        like_up = np.zeros(len(shape), bool)
        like_low = np.zeros(len(shape), bool)
        like_up[ids] = up < clear * low
        like_low[ids] = low < clear * up
        moved = d[corners]
        spread = np.max([np.linalg.norm(moved[:, a] - moved[:, b], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))],
                        axis=0)
        scale = float(np.linalg.norm(d[np.union1d(upper, lower)], axis=1).max())
        torn = like_up[corners].any(axis=1) & like_low[corners].any(axis=1) & (spread > TORN_SPREAD * scale)
        out[opening] = zone[torn]
    return out


def _opens(shape, motion, upper, lower) -> bool:
    """Whether ``motion`` (n, 3) moves an opening's two sides apart (jawOpen), not together (a
    blink): the mean distance of the upper loop's vertices to the lower loop grows."""
    from scipy.spatial import cKDTree

    def gap(points):
        return float(cKDTree(points[lower]).query(points[upper])[0].mean())

    return gap(shape + motion) > gap(shape)


def _moving_like(shape, f, opening_sides, regions, opening_motion, clear: float = 0.5) -> dict:
    """{"<opening>_<side>": the triangles of ``regions`` (either side) that move like that side's loop}.

    A triangle moves like one side when its mean deviation under the opening's shape
    (``opening_motion[opening]`` (n, 3)) is nearer than ``clear`` times its distance to the other
    side's: compared with the nearest loop vertex of each side (on the template ``shape``).
    """
    out = {}
    centroids = shape[f].mean(axis=1)
    for opening, motion in opening_motion.items():
        up_name, low_name = f"{opening}_upper", f"{opening}_lower"
        if up_name not in regions or low_name not in regions:
            continue
        d = np.asarray(motion, dtype=np.float64)
        zone = np.union1d(regions[up_name], regions[low_name])
        up, low = _motion_gaps(shape, d, centroids[zone], d[f[zone]].mean(axis=1),
                               (opening_sides[up_name], opening_sides[low_name]))
        out[up_name] = zone[up < clear * low]
        out[low_name] = zone[low < clear * up]
    return out


#: :func:`accessory_parts`: a part with less than this fraction of the largest part's area is small
SMALL_PART_AREA = 0.05
#: :func:`accessory_parts`: within this distance of an eye or mouth opening's loop (fraction of
#: the face size), a vertex is at the opening
OPENING_REACH = 0.04


def accessory_parts(mesh, conformed, level, face_size: float, options: MappingOptions | None = None) -> BoolArray:
    """(N,) bool: the vertices of a mesh's separate parts that are not the face's skin.

    Those are the parts the movement map keeps still (mostly off the face: eyeballs, teeth, a
    tongue) and the small parts (under :data:`SMALL_PART_AREA` of the largest part's area) lying
    mostly at an eye or mouth opening (within :data:`OPENING_REACH` of its loop: eyelashes, the
    shells over the eyes). Other small parts (a separately modelled nose, ears, brow cards) count
    as skin. The largest part always does.

    mesh      : faceapp.core.mesh.Mesh (its seams welded: :meth:`Mesh.welded`), N vertices
    conformed : (n, 3) float the conformed template of ``level`` (a registration's ``dense``)
    level     : the template level (triangles, neutral, opening_sides)
    """
    from scipy.spatial import cKDTree

    from faceapp.core.geometry import triangle_areas

    options = options or MappingOptions()
    components = mesh.components
    labels, part = np.unique(components, return_inverse=True)
    out = np.zeros(mesh.n_vertices, bool)
    if mesh.is_points or len(labels) == 1:
        return out
    movement = mesh_movement_map(mesh, conformed, level.triangles, opening_sides=level.opening_sides,
                                 template_neutral=level.neutral, face_size=face_size, options=options)
    out = _still_parts(components, movement.on_face, options.follow_fraction)
    triangles = mesh.triangles
    area = np.bincount(part[triangles[:, 0]], weights=triangle_areas(mesh.vertices, triangles), minlength=len(labels))
    loops = np.unique(np.concatenate([np.asarray(v, dtype=np.int64) for v in level.opening_sides.values()]))
    reach, _ = cKDTree(np.asarray(conformed, dtype=np.float64)[loops]).query(mesh.vertices)
    at_opening = np.bincount(part, weights=reach <= OPENING_REACH * face_size, minlength=len(labels))
    small_at_opening = (area < SMALL_PART_AREA * area.max()) & (at_opening >= 0.5 * np.bincount(part))
    small_at_opening[np.argmax(area)] = False
    return out | small_at_opening[part]


def _still_parts(components: IntArray, on_face: BoolArray, follow_fraction: float) -> BoolArray:
    """(N,) bool: vertices of parts that do not follow the face."""
    labels, inverse = np.unique(components, return_inverse=True)
    if len(labels) == 1:
        return np.zeros(len(components), bool)
    total = np.bincount(inverse)
    covered = np.bincount(inverse, weights=on_face.astype(float))
    follows = covered >= follow_fraction * total
    follows[np.argmax(covered)] = True
    follows &= covered > 0
    return ~follows[inverse]


def _assign_sides(p, normals, landed_on, q, f, border, opening_sides, regions, options, face_size,
                  target_edges=None, known=None) -> dict:
    """{"<opening>_<side>": target vertex ids}: the side of every target vertex that landed near
    an opening (``landed_on`` (N,) template triangle, -1 none; ``regions``: the two halves of
    each opening's neighbourhood).

    Each vertex's evidence (which region is nearer and faces its way) is then smoothed over the
    target's own connectivity within the zone: a lip is one connected surface, so its clear
    vertices decide for the few that a registration error left ambiguous. ``known`` sides
    (``movement_map``'s ``target_sides``) override the evidence and anchor the smoothing.
    """
    def distance_and_facing(region, points, point_normals):
        surface = _TemplateSurface(q, f, region, border)
        tri, _, distance, _ = surface.closest(points)
        return distance, np.einsum("ij,ij->i", point_normals, surface.normals[tri])

    out = {}
    bias = options.normal_bias * face_size
    for opening in sorted({name.rsplit("_", 1)[0] for name in opening_sides}):
        up_name, low_name = f"{opening}_upper", f"{opening}_lower"
        if up_name not in regions or low_name not in regions:
            continue
        zone = np.flatnonzero(np.isin(landed_on, np.union1d(regions[up_name], regions[low_name])))
        if len(zone) == 0:
            out[up_name] = out[low_name] = np.zeros(0, np.int64)
            continue
        d_up, facing_up = distance_and_facing(regions[up_name], p[zone], normals[zone])
        d_low, facing_low = distance_and_facing(regions[low_name], p[zone], normals[zone])
        # nearer, and facing the same way: where the lips touch, the underside of the upper lip
        # faces the top of the lower lip, so the normals tell them apart within a registration error
        score = (d_low - d_up) + bias * (facing_up - facing_low)
        # sides known from the target's structure (a cut) decide before the smoothing and after it
        fixed = np.zeros(len(zone))
        for name, sign in ((up_name, 1.0), (low_name, -1.0)):
            if known and name in known:
                fixed[np.isin(zone, np.asarray(known[name], dtype=np.int64))] = sign
        fixed_score = fixed * max(float(np.abs(score).max()), face_size)
        score = np.where(fixed != 0, fixed_score, score)
        score = _smooth_on_target(p, zone, score, target_edges, options.side_smoothing * face_size)
        score = np.where(fixed != 0, fixed_score, score)
        out[up_name] = zone[score > 0]
        out[low_name] = zone[score <= 0]
    return out


def _smooth_on_target(p, zone, values, edges, length: float) -> FloatArray:
    """``values`` (k,) on target vertices ``zone`` smoothed over the target graph: solves
    ``(I + length^2 L) x = values`` with ``L`` the graph Laplacian of edges inside the zone,
    weighted by 1 / edge length^2 (so ``length`` is a distance, whatever the mesh density)."""
    if length <= 0 or len(zone) < 2:
        return values
    from scipy.sparse.linalg import spsolve

    local = np.full(len(p), -1, np.int64)
    local[zone] = np.arange(len(zone))
    if edges is None:
        from scipy.spatial import cKDTree

        k = min(9, len(zone))
        _, index = cKDTree(p[zone]).query(p[zone], k=k)
        pairs = np.column_stack([np.repeat(np.arange(len(zone)), k - 1), index[:, 1:].ravel()])
    else:
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        pairs = local[e]
        pairs = pairs[(pairs >= 0).all(axis=1)]
    if len(pairs) == 0:
        return values
    squared = np.sum((p[zone][pairs[:, 0]] - p[zone][pairs[:, 1]]) ** 2, axis=1)
    w = 1.0 / np.maximum(squared, 1e-12 * length * length)
    m = len(zone)
    adjacency = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate(pairs.T[::-1]), np.concatenate(pairs.T))),
                              shape=(m, m))
    laplacian = sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency
    return spsolve((sp.identity(m) + length * length * laplacian).tocsc(), values)


def mesh_movement_map(target, conformed, triangles, **kwargs) -> MovementMap:
    """:func:`movement_map` for a :class:`faceapp.core.mesh.Mesh` target (normals, parts from it)."""
    if target.is_points:
        normals = target.vertex_normals
        return movement_map(target.vertices, conformed, triangles, target_normals=normals,
                            unsigned_normals=normals is None, **kwargs)
    return movement_map(target.vertices, conformed, triangles, target_normals=target.vertex_normal_estimate,
                        target_components=target.components, target_edges=target.edges, **kwargs)


def sample_texture(image, uv, wrap: bool = False) -> FloatArray:
    """(m, c) float: bilinear samples of an image at texture coordinates (OBJ/glTF convention:
    u to the right, v up from the image's bottom row).

    image : (h, w) or (h, w, c) array (any dtype; returned as float in the image's units)
    uv    : (m, 2) float; NaN rows give NaN
    wrap  : repeat the image outside [0, 1] (else clamp to the border)
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"image must have shape (h, w) or (h, w, c), got {np.shape(image)}")
    t = np.asarray(uv, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2:
        raise ValueError(f"uv must have shape (m, 2), got {t.shape}")
    h, w = img.shape[:2]
    bad = ~np.isfinite(t).all(axis=1)
    t = np.where(bad[:, None], 0.0, t)
    if wrap:
        t = t - np.floor(t)
    x = np.clip(t[:, 0], 0.0, 1.0) * (w - 1)
    y = (1.0 - np.clip(t[:, 1], 0.0, 1.0)) * (h - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    data = img.astype(np.float64)
    out = (data[y0, x0] * (1 - fx) * (1 - fy) + data[y0, x1] * fx * (1 - fy)
           + data[y1, x0] * (1 - fx) * fy + data[y1, x1] * fx * fy)
    out[bad] = np.nan
    return out


def checkerboard(size: int = 512, squares: int = 16) -> np.ndarray:
    """(size, size, 3) float in [0, 1]: a two-colour checkerboard texture (the paper's test picture)."""
    k = (np.arange(size) * squares // size)
    board = (k[:, None] + k[None, :]) % 2
    light, dark = np.array([0.92, 0.92, 0.88]), np.array([0.15, 0.2, 0.45])
    return np.where(board[:, :, None] == 1, light, dark)
