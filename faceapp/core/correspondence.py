"""Closest points on a target surface (triangle mesh, polygon mesh or point cloud) and their filters.

A :class:`SurfaceIndex` is built once per target. For a mesh it samples the surface densely
and deterministically (area-uniform: every triangle gets ``m * m`` samples on a regular
barycentric grid, ``m`` growing with its area, at least its centroid) into a
``pykdtree`` k-d tree (multi-threaded: twice as fast here as scipy's ``cKDTree``); a query
takes the triangles of the ``k`` nearest samples as candidates and projects exactly onto each
distinct one (:func:`closest_barycentric`). This is exact on meshes of any density: a sparse
468-vertex mask gets many samples per triangle, a 1M-vertex scan one per triangle. A point
cloud is indexed by its points, with PCA normals (:func:`faceapp.core.geometry.point_cloud_normals`)
unless the file gives normals, and an estimated boundary (points whose neighbourhood lies to
one side).

Matches that land on the target's open boundary (a mesh's boundary edges, a cloud's estimated
rim) are flagged ``on_boundary``: a template vertex beyond the edge of a scan would otherwise
be pulled onto the edge (SPEC section 1).

A mesh's boundary is also kept as closed curves (:attr:`SurfaceIndex.boundary_curves`): a
template opening (mouth, eye) whose place and size match one of them, a hole of the target
(:func:`match_openings`), is matched onto that hole's edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from faceapp.core.geometry import kd_tree
from faceapp.core.types import BoolArray, FloatArray, IntArray, as_finite_points, as_points, as_triangles

#: samples of the surface index of a mesh (at least one per triangle)
DEFAULT_SAMPLES = 120_000
#: nearest samples whose triangles are candidates of a query: for a mesh sampled a few times per
#: triangle (dense meshes) 4 suffice, for sparse meshes with many samples per triangle 8 (measured
#: exact against trimesh's closest points on both; 4 is 25% faster on a 50k-vertex face)
DENSE_CANDIDATES = 4
SPARSE_CANDIDATES = 8
#: neighbours used for point-cloud normals and boundary estimation
CLOUD_NEIGHBOURS = 16
#: a cloud point is on the boundary when its neighbours' centroid is this far off it in the
#: tangent plane, relative to their mean distance (0 inside a uniform patch, ~0.64 on a straight edge)
CLOUD_BOUNDARY_OFFSET = 0.4


#: match_openings: a target hole stands for a template opening when their centres are at most
#: this many opening radii apart and their radii within this ratio (measured on fitted faces:
#: matching holes 0.07-0.20 radii apart, radius ratio 0.94-1.18; other holes and the rims of
#: face scans 3.3 radii and more)
OPENING_CENTRE_TOLERANCE = 0.5
OPENING_RADIUS_RATIO = (0.6, 1.7)


@dataclass(frozen=True, eq=False)
class BoundaryCurve:
    """One closed boundary curve of a target mesh: a hole, or the outer rim of a scan.

    starts, ends : (s, 3) float  its edges' end points
    centre       : (3,) float    mean of its vertices
    radius       : float         mean distance of its vertices from the centre
    """

    starts: FloatArray
    ends: FloatArray
    centre: FloatArray
    radius: float


def closest_on_segments(points, starts, ends) -> tuple[FloatArray, FloatArray]:
    """The closest point of every query point on a set of segments, by brute force (a boundary
    curve has tens to thousands of edges, an opening tens of vertices).

    points       : (m, 3) float
    starts, ends : (s, 3) float  the segments (s >= 1)
    returns      : (m, 3) float closest points, (m,) float their distances
    """
    q = np.asarray(points, dtype=np.float64)
    a, b = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)
    edge = b - a
    length2 = np.einsum("ij,ij->i", edge, edge)
    # (m, s) position along each segment, clamped to it
    along = np.einsum("msd,sd->ms", q[:, None, :] - a[None], edge) / np.where(length2 > 0, length2, 1.0)
    along = np.clip(along, 0.0, 1.0)
    foot = a[None] + along[:, :, None] * edge[None]
    squared = np.einsum("msd,msd->ms", foot - q[:, None], foot - q[:, None])
    best = np.argmin(squared, axis=1)
    rows = np.arange(len(q))
    return foot[rows, best], np.sqrt(squared[rows, best])


def match_openings(openings, curves) -> list[tuple[FloatArray, FloatArray] | None]:
    """Each template opening's counterpart among the target's boundary curves, if it has one.

    openings : list of (k, 3) float  the current positions of each opening's loop vertices
    curves   : list of :class:`BoundaryCurve`
    returns  : per opening, None or ((k, 3) closest points on its curve, (k,) distances). A curve
               stands for an opening when their centres are at most OPENING_CENTRE_TOLERANCE
               opening radii apart and the radii within OPENING_RADIUS_RATIO; each curve serves
               one opening (the nearest first).
    """
    low, high = OPENING_RADIUS_RATIO
    pairs = []
    for i, loop in enumerate(openings):
        centre = loop.mean(axis=0)
        radius = float(np.linalg.norm(loop - centre, axis=1).mean())
        if radius <= 0:
            continue
        for j, curve in enumerate(curves):
            apart = float(np.linalg.norm(curve.centre - centre)) / radius
            if apart <= OPENING_CENTRE_TOLERANCE and low <= curve.radius / radius <= high:
                pairs.append((apart, i, j))
    matched: list = [None] * len(openings)
    used = set()
    for _, i, j in sorted(pairs):
        if matched[i] is None and j not in used:
            matched[i] = closest_on_segments(openings[i], curves[j].starts, curves[j].ends)
            used.add(j)
    return matched


@dataclass(frozen=True, eq=False)
class SurfaceMatches:
    """The closest target point of every query point.

    points       : (m, 3) float  closest points on the target
    normals      : (m, 3) float  unit target normal there (interpolated vertex normals; a cloud's point normal)
    face_normals : (m, 3) float  unit normal of the plane the match lies in (the triangle's; a cloud's point normal)
    triangles    : (m,) int      target triangle of the match (-1 for a point cloud)
    barycentric  : (m, 3) float  position in that triangle (zeros for a point cloud)
    distances    : (m,) float    distance from the query point
    on_boundary  : (m,) bool     the match lies on the target's open boundary
    unoriented   : the normals' signs are arbitrary (a point cloud's estimated normals)
    """

    points: FloatArray
    normals: FloatArray
    face_normals: FloatArray
    triangles: IntArray
    barycentric: FloatArray
    distances: FloatArray
    on_boundary: BoolArray
    unoriented: bool = False

    def __len__(self) -> int:
        return len(self.points)


def _unit(vectors: FloatArray) -> FloatArray:
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return vectors / np.where(length > 0, length, 1.0)


def _grid_barycentric(m: int) -> FloatArray:
    """(m*m, 3) float: barycentric centroids of the m*m sub-triangles of a triangle split m times."""
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    i, j = i.ravel(), j.ravel()
    up = i + j <= m - 1
    down = i + j <= m - 2
    u = np.concatenate([(i[up] + 1 / 3) / m, (i[down] + 2 / 3) / m])
    v = np.concatenate([(j[up] + 1 / 3) / m, (j[down] + 2 / 3) / m])
    return np.stack([1 - u - v, u, v], axis=1)


def surface_samples(vertices, triangles, count: int = DEFAULT_SAMPLES) -> tuple[FloatArray, IntArray]:
    """Deterministic area-uniform samples of a triangle mesh: ((s, 3) points, (s,) triangle ids).

    Every triangle gets ``m * m`` samples with ``m = ceil(sqrt(area / (total_area / count)))``
    (at least one; capped at 64), on a regular barycentric grid.
    vertices  : (n, 3) float
    triangles : (t, 3) int
    """
    v = as_points(vertices, "vertices")
    f = as_triangles(triangles, len(v), "triangles")
    corners = v[f]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    total = float(area.sum())
    if total <= 0:
        return corners.mean(axis=1), np.arange(len(f), dtype=np.int64)
    splits = np.clip(np.ceil(np.sqrt(area / (total / max(count, 1)))), 1, 64).astype(np.int64)
    points, ids = [], []
    for m in np.unique(splits):
        which = np.flatnonzero(splits == m)
        bary = _grid_barycentric(int(m))
        points.append(np.einsum("sk,tkd->tsd", bary, corners[which]).reshape(-1, 3))
        ids.append(np.repeat(which, len(bary)))
    return np.concatenate(points), np.concatenate(ids)


def closest_barycentric(a, ab, ac, points) -> FloatArray:
    """(m, 3) float: barycentric coordinates of the closest point of each triangle to its point.

    a, ab, ac : (m, 3) float  a corner of each triangle and its two edges from it (b - a, c - a)
    points    : (m, 3) float  one query point per triangle

    Ericson's region tests (Real-Time Collision Detection, 5.1.5), vectorised: a vertex, an edge
    or the interior. A degenerate triangle (a segment or a point) gets its closest corner or edge
    point through the same tests; its interior case (zero area) falls back to the nearest corner.
    """
    ap = points - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = ap - ab
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = ap - ac
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        total = va + vb + vc
        v, w = vb / total, vc / total                                    # the interior
        bary = np.stack([1.0 - v - w, v, w], axis=1)
        # Ericson's tests in his order, the first that holds wins: applied here last to first
        on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        t = (d4 - d3)[on_bc] / ((d4 - d3) + (d5 - d6))[on_bc]
        bary[on_bc] = np.stack([np.zeros_like(t), 1.0 - t, t], axis=1)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2[on_ac] / (d2 - d6)[on_ac]
        bary[on_ac] = np.stack([1.0 - t, np.zeros_like(t), t], axis=1)
        bary[(d6 >= 0) & (d5 <= d6)] = (0.0, 0.0, 1.0)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1[on_ab] / (d1 - d3)[on_ab]
        bary[on_ab] = np.stack([1.0 - t, t, np.zeros_like(t)], axis=1)
        bary[(d3 >= 0) & (d4 <= d3)] = (0.0, 1.0, 0.0)
        bary[(d1 <= 0) & (d2 <= 0)] = (1.0, 0.0, 0.0)
    bad = ~np.isfinite(bary).all(axis=1)
    if bad.any():                                                        # zero-area triangles
        corners = np.stack([a[bad], a[bad] + ab[bad], a[bad] + ac[bad]], axis=1)
        nearest = np.argmin(np.linalg.norm(corners - points[bad][:, None], axis=2), axis=1)
        bary[bad] = np.eye(3)[nearest]
    return bary


class SurfaceIndex:
    """Closest-point queries on one target surface, built once.

    vertices  : (n, 3) float  target positions (never moved)
    triangles : (t, 3) int    target triangles (a polygon mesh's fan triangulation), or None/empty
                              for a point cloud
    normals   : (n, 3) float  per-vertex normals to use (a cloud's file normals), or None to estimate
    samples   : number of surface samples of a mesh (more: exact for queries farther from it)
    candidates: nearest samples whose triangles are projected onto per query (default: 4 for a
                mesh with fewer than 4 samples per triangle, else 8)
    """

    def __init__(self, vertices, triangles=None, normals=None, *, samples: int = DEFAULT_SAMPLES,
                 candidates: int | None = None):
        self.vertices = as_finite_points(vertices, "target vertices")
        if len(self.vertices) == 0:
            raise ValueError("the target has no vertices")
        f = np.zeros((0, 3), np.int64) if triangles is None else as_triangles(triangles, len(self.vertices))
        self.triangles = f
        self.candidates = candidates
        if normals is not None:
            normals = _unit(as_points(normals, "normals"))
            if len(normals) != len(self.vertices):
                raise ValueError("normals must have one row per target vertex")
        if self.is_points:
            from faceapp.core.geometry import point_cloud_normals

            self._tree = kd_tree(self.vertices)
            # each point's nearest points (itself first): the normals' and the boundary's neighbours
            k = min(CLOUD_NEIGHBOURS + 1, len(self.vertices))
            distance, index = self._tree.query(self.vertices, k=k)
            distance, index = distance.reshape(-1, k), np.asarray(index, dtype=np.int64).reshape(-1, k)
            self.vertex_normals = normals if normals is not None else point_cloud_normals(
                self.vertices, CLOUD_NEIGHBOURS, neighbour_index=index)
            self.normals_estimated = normals is None
            self.face_normals = self.vertex_normals
            self.boundary_vertex = self._cloud_boundary(distance, index)
            self.triangle_boundary_edge = np.zeros((0, 3), bool)
        else:
            from faceapp.core.geometry import triangle_normals, vertex_normals

            self.normals_estimated = False
            weighted = triangle_normals(self.vertices, f, unit=False)
            self.face_normals = _unit(weighted)
            self.vertex_normals = normals if normals is not None else vertex_normals(self.vertices, f, weighted)
            self._mark_boundary()
            points, self._sample_triangle = surface_samples(self.vertices, f, samples)
            self._tree = kd_tree(points)
            corners = self.vertices[f]
            # one row per triangle: a corner and its two edges (one gather per query)
            self._corner_and_edges = np.ascontiguousarray(np.concatenate(
                [corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]], axis=1))
            if self.candidates is None:
                self.candidates = DENSE_CANDIDATES if len(points) < 4 * len(f) else SPARSE_CANDIDATES
        self.candidates = int(self.candidates or 1)

    @classmethod
    def from_mesh(cls, mesh, **options) -> "SurfaceIndex":
        """The index of a :class:`faceapp.core.mesh.Mesh` (its triangulation, or its points);
        a mesh's texture seams are joined first (:meth:`~faceapp.core.mesh.Mesh.welded`), so they
        are neither boundaries that drop matches nor creases of the normals, and its triangles
        wound consistently (:attr:`~faceapp.core.mesh.Mesh.oriented_triangles`)."""
        mesh = mesh.welded()[0]
        normals = mesh.vertex_normals if mesh.is_points else None
        triangles = None if mesh.is_points else mesh.oriented_triangles
        return cls(mesh.vertices, triangles, normals, **options)

    @property
    def is_points(self) -> bool:
        return len(self.triangles) == 0

    @cached_property
    def diagonal(self) -> float:
        """Bounding-box diagonal of the target."""
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def flipped(self) -> "SurfaceIndex":
        """The same index with every normal reversed (for a target whose faces wind inward)."""
        other = object.__new__(SurfaceIndex)
        other.__dict__.update(self.__dict__)
        other.vertex_normals = -self.vertex_normals
        other.face_normals = -self.face_normals
        return other

    # ------------------------------------------------------------------ boundary
    def _mark_boundary(self) -> None:
        from faceapp.core.geometry import boundary_edge_flags

        f = self.triangles
        # edge k of triangle t joins corners k and k+1: it is a boundary edge when one triangle uses it
        self.triangle_boundary_edge = boundary_edge_flags(f)
        boundary = np.zeros(len(self.vertices), bool)
        edge_corners = [(0, 1), (1, 2), (2, 0)]
        for k, (a, b) in enumerate(edge_corners):
            on = self.triangle_boundary_edge[:, k]
            boundary[f[on, a]] = True
            boundary[f[on, b]] = True
        self.boundary_vertex = boundary

    def _cloud_boundary(self, distance: FloatArray, index: IntArray) -> BoolArray:
        """(n,) bool: points off-centre among their neighbours (``distance``, ``index``: (n, k),
        each point's nearest points, itself first)."""
        p = self.vertices
        if index.shape[1] < 4:
            return np.zeros(len(p), bool)
        neighbours = index[:, 1:]
        offset = np.stack([p[:, axis][neighbours].mean(axis=1) for axis in range(3)], axis=1) - p
        normal = self.vertex_normals
        offset -= np.einsum("ij,ij->i", offset, normal)[:, None] * normal
        spread = distance[:, 1:].mean(axis=1)
        return np.linalg.norm(offset, axis=1) > CLOUD_BOUNDARY_OFFSET * np.where(spread > 0, spread, np.inf)

    @cached_property
    def boundary_curves(self) -> list[BoundaryCurve]:
        """The mesh's boundary as closed curves, one per connected run of boundary edges (none for
        a point cloud or a closed mesh)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        if self.is_points or not self.triangle_boundary_edge.any():
            return []
        f = self.triangles
        edges = np.concatenate([f[self.triangle_boundary_edge[:, k]][:, [k, (k + 1) % 3]] for k in range(3)])
        used, compact = np.unique(edges, return_inverse=True)
        compact = compact.reshape(-1, 2)
        graph = coo_matrix((np.ones(len(compact)), (compact[:, 0], compact[:, 1])), shape=(len(used), len(used)))
        count, label = connected_components(graph, directed=False)
        curves = []
        for c in range(count):
            points = self.vertices[used[label == c]]
            centre = points.mean(axis=0)
            own = compact[label[compact[:, 0]] == c]
            curves.append(BoundaryCurve(starts=self.vertices[used[own[:, 0]]], ends=self.vertices[used[own[:, 1]]],
                                        centre=centre, radius=float(np.linalg.norm(points - centre, axis=1).mean())))
        return curves

    # ------------------------------------------------------------------ queries
    def closest(self, points, search_radius: float | None = None, candidates: int | None = None) -> SurfaceMatches:
        """The closest target point of every query point.

        points        : (m, 3) float
        search_radius : only look this far (target units): a point with no surface sample that
                        close gets distance inf (its other fields are placeholders). A caller
                        that rejects matches beyond some distance passes a radius a little
                        larger than it: far points then cost little to query
        candidates    : at most this many nearest samples' triangles (default: the index's); fewer
                        are faster and may miss the closest triangle by a fraction of a target
                        triangle (k=4 instead of 8 on a 20k-vertex remesh: 4% of queries, by up to
                        0.1% of face size), which a coarse template's fit does not feel
        """
        q = np.ascontiguousarray(as_finite_points(points, "query points"), dtype=np.float64)
        bound = None if search_radius is None or not np.isfinite(search_radius) else float(search_radius)
        if self.is_points:
            distance, index = self._tree.query(q, k=1, distance_upper_bound=bound)
            index = np.asarray(index, dtype=np.int64)
            missing = index >= len(self.vertices)
            index[missing] = 0
            return SurfaceMatches(
                points=self.vertices[index], normals=self.vertex_normals[index],
                face_normals=self.vertex_normals[index], triangles=np.full(len(q), -1, np.int64),
                barycentric=np.zeros((len(q), 3)), distances=np.asarray(distance, dtype=np.float64),
                on_boundary=self.boundary_vertex[index], unoriented=self.normals_estimated)
        k = min(self.candidates if candidates is None else max(int(candidates), 1), self.candidates, self._tree.n)
        _, sample = self._tree.query(q, k=k, distance_upper_bound=bound)
        sample = np.asarray(sample, dtype=np.int64).reshape(len(q), k)
        found = sample < self._tree.n                                   # False: no sample within the radius
        # the k nearest samples' triangles, each distinct one projected onto once
        candidate = np.where(found, self._sample_triangle[np.minimum(sample, self._tree.n - 1)], -1)
        candidate = np.sort(candidate, axis=1)                          # (m, k), missing (-1) first
        distinct = candidate >= 0
        distinct[:, 1:] &= candidate[:, 1:] != candidate[:, :-1]
        none = ~distinct.any(axis=1)
        distinct[none, -1] = True                                       # a placeholder pair (triangle 0)
        candidate[none, -1] = 0
        row, column = np.nonzero(distinct)
        pair_triangle = candidate[row, column]
        gathered = self._corner_and_edges[pair_triangle]
        a, ab, ac = gathered[:, 0:3], gathered[:, 3:6], gathered[:, 6:9]
        pair_bary = closest_barycentric(a, ab, ac, q[row])
        pair_points = a + pair_bary[:, 1:2] * ab + pair_bary[:, 2:3] * ac
        squared = np.full(candidate.shape, np.inf)
        offset = pair_points - q[row]
        squared[row, column] = np.einsum("ij,ij->i", offset, offset)
        best = np.argmin(squared, axis=1)
        rows = np.arange(len(q))
        triangle = candidate[rows, best]
        pair = np.flatnonzero(distinct.ravel())                      # flat (m, k) index of every pair
        chosen = np.searchsorted(pair, rows * k + best)
        closest, bary = pair_points[chosen], pair_bary[chosen]
        normals = _unit(np.einsum("mk,mkd->md", bary, self.vertex_normals[self.triangles[triangle]]))
        distances = np.sqrt(squared[rows, best])
        distances[none] = np.inf
        return SurfaceMatches(
            points=closest, normals=normals, face_normals=self.face_normals[triangle], triangles=triangle,
            barycentric=bary, distances=distances, on_boundary=self._on_boundary(triangle, bary))

    def _on_boundary(self, triangle: IntArray, bary: FloatArray, tolerance: float = 1e-6) -> BoolArray:
        """Whether barycentric positions lie on a boundary edge or boundary vertex of their triangle."""
        zero = bary <= tolerance                                     # (m, 3): coordinate k vanishes
        edges = self.triangle_boundary_edge[triangle]                # edge k joins corners k, k+1
        # the point lies on edge k (corners k, k+1) when the opposite coordinate (k+2) vanishes
        on_edge = (zero[:, [2, 0, 1]] & edges).any(axis=1)
        corner_vertex = self.triangles[triangle]
        on_vertex = ((bary >= 1 - tolerance) & self.boundary_vertex[corner_vertex]).any(axis=1)
        return on_edge | on_vertex

    def distances(self, points) -> FloatArray:
        """(m,) float: distance of every query point to the target surface."""
        return self.closest(points).distances

    def nearest_point(self, points) -> IntArray:
        """(m,) int: the nearest indexed point (a cloud's point, a mesh's surface sample) of each."""
        q = np.ascontiguousarray(as_finite_points(points, "query points"), dtype=np.float64)
        return np.asarray(self._tree.query(q, k=1)[1], dtype=np.int64)


def compatible_matches(matches: SurfaceMatches, query_points, query_normals, max_distance: float,
                       max_angle_degrees: float = 45.0, keep_boundary: bool = False) -> BoolArray:
    """(m,) bool: matches kept by the distance, normal-compatibility and boundary filters.

    query_points  : (m, 3) float  the points that were matched (template vertices)
    query_normals : (m, 3) float  their unit normals
    max_distance  : longest accepted match, in the target's units (a fraction of the face size)

    A point cloud's estimated normals have no reliable sign (a flat patch has no inside), so
    for its matches the angle is taken between lines, not directions.
    """
    qn = as_points(query_normals, "query normals")
    if len(qn) != len(matches):
        raise ValueError("query normals must have one row per match")
    cos = np.einsum("ij,ij->i", qn, matches.normals)
    if matches.unoriented:
        cos = np.abs(cos)
    keep = (matches.distances <= max_distance) & (cos >= np.cos(np.radians(max_angle_degrees)))
    if not keep_boundary:
        keep &= ~matches.on_boundary
    return keep
