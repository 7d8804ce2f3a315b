"""Per-vertex and per-triangle geometric quantities of triangle meshes and point clouds."""

from __future__ import annotations

import numpy as np

from faceapp.core.types import BoolArray, FloatArray, IntArray, as_points, as_triangles


def triangle_normals(vertices, triangles, unit: bool = True) -> FloatArray:
    """Normals of every triangle (area-weighted, i.e. twice the area long, unless ``unit``).

    vertices  : (n, 3) float
    triangles : (t, 3) int
    returns   : (t, 3) float
    """
    v = as_points(vertices, "vertices")
    f = as_triangles(triangles, len(v), "triangles")
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    if not unit:
        return cross
    length = np.linalg.norm(cross, axis=1, keepdims=True)
    return cross / np.where(length > 0, length, 1.0)


def triangle_areas(vertices, triangles) -> FloatArray:
    """(t,) float: area of every triangle."""
    return 0.5 * np.linalg.norm(triangle_normals(vertices, triangles, unit=False), axis=1)


def vertex_normals(vertices, triangles, weighted_normals=None) -> FloatArray:
    """(n, 3) float: unit area-weighted vertex normals (zero rows for unused vertices).

    vertices  : (n, 3) float
    triangles : (t, 3) int
    weighted_normals : (t, 3) float, the triangles' ``triangle_normals(unit=False)`` when the
                caller has them (a 3M-vertex scan's cross products take a second)
    """
    v = as_points(vertices, "vertices")
    weighted = triangle_normals(v, triangles, unit=False) if weighted_normals is None else weighted_normals
    corners = np.asarray(triangles, dtype=np.int64).reshape(-1)
    per_corner = np.repeat(weighted, 3, axis=0)
    normals = np.stack([np.bincount(corners, weights=per_corner[:, axis], minlength=len(v))
                        for axis in range(3)], axis=1)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


class VertexNormals:
    """Unit area-weighted vertex normals of a mesh whose vertices move and whose triangles stay:
    the same values as :func:`vertex_normals`, 1.6 times faster on the registration's
    template levels (the corner-to-vertex sums are one sparse product, built once).

    triangles  : (t, 3) int
    n_vertices : number of vertices
    """

    def __init__(self, triangles, n_vertices: int):
        import scipy.sparse as sp

        self.triangles = as_triangles(triangles, n_vertices, "triangles")
        corners = self.triangles.reshape(-1)
        # row v sums its triangles in corner order, as vertex_normals' bincount does
        self._corner_sum = sp.csr_matrix(
            (np.ones(len(corners)), (corners, np.repeat(np.arange(len(self.triangles)), 3))),
            shape=(int(n_vertices), len(self.triangles)))

    def __call__(self, vertices) -> FloatArray:
        """(n, 3) float: the unit normals at ``vertices`` (n, 3)."""
        v = np.asarray(vertices, dtype=np.float64)
        f = self.triangles
        first = v[f[:, 0]]
        u, w = v[f[:, 1]] - first, v[f[:, 2]] - first
        cross = np.empty_like(u)                          # np.cross's products, without its overhead
        cross[:, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
        cross[:, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
        cross[:, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
        normals = self._corner_sum @ cross
        length = np.sqrt((normals * normals).sum(axis=1))[:, None]
        return normals / np.where(length > 0, length, 1.0)


def kd_tree(points):
    """A pykdtree k-d tree of ``points`` ((n, 3), kept as float64; query it with float64 points).
    Its queries use every core through OpenMP and, like scipy's, mark a neighbour missing within
    ``distance_upper_bound`` by index ``n``; indices come back as uint32."""
    from pykdtree.kdtree import KDTree

    return KDTree(np.ascontiguousarray(points, dtype=np.float64))


def point_cloud_normals(points, neighbours: int = 16, neighbour_index=None) -> FloatArray:
    """(m, 3) float: unit PCA normals of each point's ``neighbours`` nearest points.

    neighbour_index : (m, >= neighbours) int, each point's nearest points (itself first), when the
                      caller has them already (None: queried here)
    Oriented away from the cloud's centroid (right for a face or head seen from outside).
    """
    p = np.ascontiguousarray(as_points(points), dtype=np.float64)
    if len(p) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(p), 1))
    k = min(neighbours, len(p))
    if neighbour_index is None:
        _, neighbour_index = kd_tree(p).query(p, k=k)
    index = np.asarray(neighbour_index, dtype=np.int64).reshape(len(p), -1)[:, :k]
    # one contiguous (m, k) gather per coordinate, centred per point: 1.6x faster than (m, k, 3)
    local = [p[:, axis][index] for axis in range(3)]
    for coordinate in local:
        coordinate -= coordinate.mean(axis=1, keepdims=True)
    covariance = np.empty((len(p), 3, 3))
    for i in range(3):                                                       # six sums, not one einsum
        for j in range(i, 3):
            covariance[:, i, j] = covariance[:, j, i] = np.einsum("mk,mk->m", local[i], local[j])
    normals = smallest_eigenvectors(covariance)
    outward = p - p.mean(axis=0)
    normals *= np.where(np.einsum("ij,ij->i", normals, outward) < 0, -1.0, 1.0)[:, None]
    return normals


def cleaned_cloud(points, neighbours: int = 16, normal_neighbours: int = 32,
                  isolation: float = 3.0) -> tuple[IntArray, FloatArray, FloatArray]:
    """A noisy point cloud made to look like its surface (for display, not for fitting).

    Drops isolated points (whose ``neighbours``-th neighbour is more than ``isolation`` times the
    median such distance away: stray outliers), moves every kept point onto the PCA plane of its
    ``neighbours`` nearest kept points (removes the scanner's noise across the surface) and gives
    it the PCA normal of its ``normal_neighbours`` nearest (smooth shading).

    points  : (m, 3) float
    returns : ((k,) int indices of the kept points, (k, 3) float their new positions, (k, 3) float
              unit normals oriented like :func:`point_cloud_normals`)
    """
    p = np.ascontiguousarray(as_points(points), dtype=np.float64)
    k = min(max(normal_neighbours, neighbours) + 1, len(p))
    if len(p) <= neighbours + 1:
        return np.arange(len(p)), p.copy(), point_cloud_normals(p, k, None)
    distance, _ = kd_tree(p).query(p, k=neighbours + 1)
    reach = distance[:, neighbours]
    typical = np.median(reach)
    # (a cloud of mostly repeated points has no typical spacing: then none is called isolated)
    kept = np.flatnonzero(reach <= isolation * typical) if typical > 0 else np.arange(len(p))
    q = p[kept]
    k = min(k, len(q))
    _, index = kd_tree(q).query(q, k=k)
    index = np.asarray(index, dtype=np.int64)
    near = index[:, :min(neighbours + 1, k)]
    plane_normals = point_cloud_normals(q, near.shape[1], near)
    offset = np.einsum("ij,ij->i", q - q[near].mean(axis=1), plane_normals)
    return kept, q - offset[:, None] * plane_normals, point_cloud_normals(q, k, index)


def front_triangulation(projected, reach, cell: float, depth_tolerance: float,
                        edge_factor: float = 3.0) -> tuple[IntArray, IntArray]:
    """A sparse cloud's surface as one view sees it: the Delaunay triangulation, in the image
    plane, of the points at the front.

    projected       : (m, 3) float  image x, y and depth of each point (any consistent units)
    reach           : (m,) float    each point's local spacing (e.g. its 6th neighbour's distance)
    cell            : image cells this wide hold the front depth (about two point spacings)
    depth_tolerance : a point at most this far behind the nearest front depth of its cell and
                      the 8 around it is at the front
    edge_factor     : triangles with an edge longer than this times their corners' largest
                      ``reach`` (in 3D, from the image x, y and depth) bridge a gap: dropped
    returns         : ((v,) int the front points, (t, 3) int triangles indexing them)
    """
    from scipy.ndimage import minimum_filter
    from scipy.spatial import Delaunay, QhullError

    p = np.asarray(projected, dtype=np.float64)
    cells = np.floor(p[:, :2] / cell).astype(np.int64)
    cells -= cells.min(axis=0) - 1
    front = np.full(cells.max(axis=0) + 2, np.inf)
    np.minimum.at(front, (cells[:, 0], cells[:, 1]), p[:, 2])
    front = minimum_filter(front, size=3, mode="constant", cval=np.inf)
    visible = np.flatnonzero(p[:, 2] <= front[cells[:, 0], cells[:, 1]] + depth_tolerance)
    if len(visible) < 3:
        return visible, np.zeros((0, 3), np.int64)
    try:
        triangles = Delaunay(p[visible, :2]).simplices.astype(np.int64)
    except QhullError:        # all on one line
        return visible, np.zeros((0, 3), np.int64)
    corners = p[visible][triangles]                                          # (t, 3, 3)
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    limit = edge_factor * np.asarray(reach, dtype=np.float64)[visible][triangles].max(axis=1)
    return visible, triangles[longest <= limit]


def smallest_eigenvectors(matrices) -> FloatArray:
    """(m, 3) float: a unit eigenvector of the smallest eigenvalue of each symmetric 3x3 matrix.

    matrices : (m, 3, 3) float, symmetric (a point's neighbourhood covariance)

    In closed form, about three times faster than ``numpy.linalg.eigh`` on many small matrices:
    the eigenvalue by Smith's trigonometric formula (Comm. ACM 4(4), 1961), the vector as the
    longest cross product of two rows of ``A - lambda I``. Where that is ill-defined (the two
    smallest eigenvalues nearly equal, as on a line of points, or a zero matrix), ``eigh``'s
    vector is used. The sign is arbitrary, as ``eigh``'s.
    """
    a = np.asarray(matrices, dtype=np.float64)
    a00, a01, a02, a11, a12, a22 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2], a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = det / (2.0 * p ** 3)
    phi = np.arccos(np.clip(np.nan_to_num(r), -1.0, 1.0)) / 3.0
    smallest = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    c00, c11, c22 = a00 - smallest, a11 - smallest, a22 - smallest
    # rows (c00, a01, a02), (a01, c11, a12), (a02, a12, c22) of A - lambda I and their cross products
    crosses = np.stack([
        np.stack([a01 * a12 - a02 * c11, a02 * a01 - c00 * a12, c00 * c11 - a01 * a01], axis=1),
        np.stack([a01 * c22 - a02 * a12, a02 * a02 - c00 * c22, c00 * a12 - a01 * a02], axis=1),
        np.stack([c11 * c22 - a12 * a12, a12 * a02 - a01 * c22, a01 * a12 - c11 * a02], axis=1)], axis=1)
    squared = np.einsum("mkd,mkd->mk", crosses, crosses)
    best = np.argmax(squared, axis=1)
    rows = np.arange(len(a))
    length = np.sqrt(squared[rows, best])
    vectors = crosses[rows, best] / np.where(length > 0, length, 1.0)[:, None]
    # the cross product is reliable when it is long against the rows' own size
    scale = np.maximum(np.abs(a).max(axis=(1, 2)) + np.abs(smallest), np.finfo(float).tiny) ** 2
    unsure = ~(length > 1e-6 * scale) | ~np.isfinite(vectors).all(axis=1)
    if unsure.any():
        vectors[unsure] = np.linalg.eigh(a[unsure])[1][:, :, 0]
    return vectors


def coincident_points(points, labels=None) -> tuple[IntArray, IntArray]:
    """The distinct positions of ``points`` ((n, 3) float), in order of first appearance:
    ((m,) int the first point at each position, (n,) int which of them every point is).

    Exact equality (-0.0 and 0.0 are the same point): a file that repeats a vertex at a texture
    seam or an STL's triangle corners repeat the same numbers. ``labels`` ((n,) int, optional):
    points with different labels are never merged (e.g. the two rims of a cut).
    One float key per point finds the candidates (equal points always share it); only those are
    compared exactly, so a mesh without repeats costs one sort (3.2M points: 0.9 s, 4.3 s by a
    lexsort of all the coordinates).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3) + 0.0
    n = len(p)
    columns = p if labels is None else np.column_stack([p, np.asarray(labels, dtype=np.float64).reshape(n)])
    key = columns @ np.array([1.0, np.pi, np.e, np.sqrt(2.0)])[:columns.shape[1]]
    order = np.argsort(key, kind="stable")
    same = key[order][1:] == key[order][:-1]
    group = np.arange(n, dtype=np.int64)
    if same.any():
        flagged = np.zeros(n, bool)
        flagged[order[1:][same]] = True
        flagged[order[:-1][same]] = True
        candidates = np.flatnonzero(flagged)                 # increasing: first appearance first
        rows = columns[candidates]
        exact = np.lexsort(rows.T[::-1])
        new = np.ones(len(candidates), dtype=bool)
        new[1:] = np.any(rows[exact][1:] != rows[exact][:-1], axis=1)
        run = np.cumsum(new) - 1
        first_of_run = np.full(int(new.sum()), n, dtype=np.int64)
        np.minimum.at(first_of_run, run, candidates[exact])
        group[candidates[exact]] = first_of_run[run]
    first, index = np.unique(group, return_inverse=True)
    return first, index.ravel()


def unique_pairs(pairs) -> tuple[IntArray, IntArray, IntArray]:
    """The distinct rows of ``pairs`` ((m, 2) int >= 0), sorted, with how often each occurs and
    which one every row is: ((e, 2) int, (e,) int, (m,) int).

    The same as ``np.unique(pairs, axis=0, return_counts=True, return_inverse=True)``, through one
    int64 key per row (several times faster than numpy's row-wise unique).
    """
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    span = np.int64(p.max() + 1) if len(p) else np.int64(1)
    keys, inverse, counts = np.unique(p[:, 0] * span + p[:, 1], return_inverse=True, return_counts=True)
    return np.stack([keys // span, keys % span], axis=1), counts, inverse.ravel()


def _triangle_edge_keys(f) -> tuple[IntArray, IntArray, IntArray]:
    """Edge k of every triangle (corners k, k + 1) of (t, 3) triangles ``f``, edge k of all the
    triangles one block after the other: ((3t,) start vertex, (3t,) end vertex, (3t,) int64 key
    of the undirected edge, the same for both directions)."""
    span = np.int64(f.max() + 1) if len(f) else np.int64(1)
    start, end = f.T.reshape(-1), f[:, [1, 2, 0]].T.reshape(-1)
    return start, end, np.minimum(start, end) * span + np.maximum(start, end)


def consistently_oriented(vertices, triangles) -> IntArray:
    """(t, 3) int: the triangles with their winding made consistent across every shared edge.

    Each connected patch (triangles joined by edges that exactly two of them use) is walked
    breadth-first, and a triangle that runs over a shared edge in its neighbour's direction is
    turned. Of the two windings of a patch, the one covering more of its area as given is kept:
    a consistent mesh comes back unchanged, and one wound inward all over stays inward. A mesh
    that cannot be oriented (a Moebius strip) keeps one break.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    t = len(f)
    if t < 2:
        return f.copy()
    start, _, keys = _triangle_edge_keys(f)                          # edge k of triangle i at k t + i
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    pair = np.flatnonzero(ordered[1:] == ordered[:-1])
    # edges used by exactly two triangles: not three or more
    manifold = np.ones(len(pair), bool)
    manifold &= (pair + 2 >= len(ordered)) | (ordered[np.minimum(pair + 2, len(ordered) - 1)] != ordered[pair])
    manifold &= (pair == 0) | (ordered[np.maximum(pair - 1, 0)] != ordered[pair])
    a, b = order[pair[manifold]], order[pair[manifold] + 1]
    same = start[a] == start[b]                                       # same direction: they disagree
    if not same.any():
        return f.copy()
    low, high = np.minimum(a % t, b % t), np.maximum(a % t, b % t)
    _, first = np.unique(low * np.int64(t) + high, return_index=True)
    a, b, same = a[first], b[first], same[first]                      # one shared edge per neighbour pair
    n_nodes = t + 1                                                   # node t: one root per patch
    patches, patch = connected_components(coo_matrix((np.ones(len(a)), (a % t, b % t)), shape=(t, t)),
                                          directed=False)
    roots = np.unique(patch, return_index=True)[1]
    rows = np.concatenate([a % t, np.full(len(roots), t)])
    cols = np.concatenate([b % t, roots])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_nodes, n_nodes)).tocsr()
    _, predecessor = breadth_first_order(graph, t, directed=False, return_predecessors=True)
    parent = predecessor[:t]
    # 1 + (1 when the two triangles of a shared edge disagree), looked up along the tree's edges
    lookup = coo_matrix((same.astype(np.int8) + 1, (a % t, b % t)), shape=(t, t)).tocsr()
    lookup = lookup + lookup.T
    flip = np.zeros(t, np.int8)
    has_parent = parent < t
    flip[has_parent] = np.asarray(lookup[np.flatnonzero(has_parent), parent[has_parent]]).ravel() - 1
    # parity to the patch root by pointer jumping
    up = np.where(has_parent, parent, np.arange(t))
    while True:
        nxt = up[up]
        flip = flip ^ np.where(up != np.arange(t), flip[up], 0).astype(np.int8)
        if np.array_equal(nxt, up):
            break
        up = nxt
    areas = triangle_areas(vertices, f)
    turned = np.bincount(patch, weights=areas * flip, minlength=patches)
    total = np.bincount(patch, weights=areas, minlength=patches)
    flip = flip.astype(bool) ^ (turned > 0.5 * total)[patch]
    out = f.copy()
    out[flip] = out[flip][:, ::-1]
    return out


def triangle_edge_pairs(triangles) -> IntArray:
    """(3t, 2) int: every triangle's three edges as (low, high) vertex pairs, edge k of all the
    triangles (corners k, k + 1) one block after the other."""
    f = np.asarray(triangles, dtype=np.int64)
    return np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)


def boundary_edge_flags(triangles) -> BoolArray:
    """(t, 3) bool: edge k of each triangle (corners k, k + 1) is used by this triangle only.

    One sort of the edge keys (5x faster than a unique with counts and inverse on a 6M-triangle
    scan): an edge is a boundary edge when its key occurs once.
    """
    f = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    _, _, keys = _triangle_edge_keys(f)
    ordered = np.sort(keys)
    repeated = ordered[1:] == ordered[:-1]
    once = np.ones(len(ordered), bool)
    once[1:] &= ~repeated
    once[:-1] &= ~repeated
    singles = ordered[once]
    if len(singles) == 0:
        return np.zeros((len(f), 3), bool)
    at = np.minimum(np.searchsorted(singles, keys), len(singles) - 1)
    return (singles[at] == keys).reshape(3, -1).T.copy()


def triangle_edges(triangles) -> IntArray:
    """(e, 2) int: the unique undirected edges of a triangle mesh, sorted (low, high) pairs."""
    return unique_pairs(triangle_edge_pairs(triangles))[0]
