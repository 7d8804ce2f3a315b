"""Quality checks of transferred expressions (what ``report.json`` calls ``quality``).

All on arrays: the target (its own vertices and triangles, deviations in its vertex order) or
the conformed template (the target's face in template topology). Lengths are reported as
fractions of the face size.

- :func:`flipped_triangles`: triangles whose normal turns over (more than 90 degrees) in a shape;
- :func:`largest_displacement_outside`: how far anything moves off the face region;
- :func:`mirror_pairs` / :func:`asymmetry`: left/right symmetry of symmetric AUs (and of the
  L/R halves of sided ones), on the conformed template, whose vertices have mirror partners;
- :func:`opening_gap`: the remaining gap between the lips or lids (blink closure, lip contact).
"""

from __future__ import annotations

import numpy as np

from faceapp.core.types import BoolArray, FloatArray, IntArray, as_finite_points, as_triangles


def _batch(deviations, n: int) -> FloatArray:
    """(s, n, 3) view of one or a batch of deviations, float32 or float64 as given (no copy)."""
    d = np.asarray(deviations)
    if not np.issubdtype(d.dtype, np.floating):
        d = d.astype(np.float64)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (n, 3):
        raise ValueError(f"deviations must have shape (s, {n}, 3), got {np.shape(deviations)}")
    return d


#: triangles smaller than this fraction of the median neutral triangle are slivers: they turn over
#: at the slightest motion (a decimated scan has them by the thousand, and a mapping onto them
#: from a coarser template turns some), too small for the fold to show; not counted (and left be
#: by :func:`faceapp.core.folds.unfold_deviations`)
SLIVER_AREA = 0.1
#: the checks below work through the shapes in chunks of about this many (triangle or vertex)
#: rows, so that a 3M-vertex scan with 120 shapes needs a few hundred MB, not tens of GB
CHUNK_ROWS = 2_000_000


def _chunk(rows: int) -> int:
    """Shapes per chunk when each shape has ``rows`` rows."""
    return max(1, CHUNK_ROWS // max(int(rows), 1))


def moving_vertices(deviations, n: int) -> BoolArray:
    """(n,) bool: vertices that any of the deviations (s, n, 3) moves at all."""
    d = _batch(deviations, n)
    moving = np.zeros(n, bool)
    step = _chunk(n)
    for start in range(0, len(d), step):
        moving |= (d[start:start + step] != 0).any(axis=(0, 2))
    return moving


def flipped_triangles(neutral, deviations, triangles, within=None, moving=None):
    """(s,) int: per shape, triangles whose normal turns by more than 90 degrees.

    Slivers (neutral area below :data:`SLIVER_AREA` of the median, as decimated scans have by
    the thousand) flip at the slightest motion without a visible fold and are not counted. The
    registration's own measure (:func:`faceapp.core.metrics.flipped_triangle_mask`) also removes
    a global rotation per pose, which a deviation from the neutral does not have.
    neutral    : (n, 3) float
    deviations : (s, n, 3) or (n, 3) float (float32 is not copied to float64 as a whole)
    triangles  : (t, 3) int
    within     : (t,) bool, optional: then returns ((s,) all, (s,) among these triangles), one pass
    moving     : (n,) bool, optional: the vertices any deviation moves (computed when None); a
                 triangle with no moving corner cannot turn and is not looked at
    """
    v = as_finite_points(neutral, "neutral")
    f = as_triangles(triangles, len(v), "triangles")
    d = _batch(deviations, len(v))
    subset = np.ones(len(f), bool) if within is None else np.asarray(within, dtype=bool).reshape(len(f))
    counts, counts_within = np.zeros(len(d), np.int64), np.zeros(len(d), np.int64)
    if len(f):
        before = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        area = np.linalg.norm(before, axis=1)
        moves = moving_vertices(d, len(v)) if moving is None else np.asarray(moving, dtype=bool).reshape(len(v))
        keep = (area >= SLIVER_AREA * np.median(area)) & moves[f].any(axis=1)
        f, before, subset = f[keep], before[keep], subset[keep]
        used, corner = np.unique(f, return_inverse=True)          # only the kept triangles' corners
        corner = corner.reshape(f.shape)
        # the deformed edges are the neutral ones plus the deviations' differences, in the
        # deviations' own precision (edges, not positions: float32 loses nothing of a small edge)
        edge_1 = (v[f[:, 1]] - v[f[:, 0]]).astype(d.dtype)
        edge_2 = (v[f[:, 2]] - v[f[:, 0]]).astype(d.dtype)
        before = before.astype(d.dtype)
        step = _chunk(max(len(f), len(used)))
        for start in range(0, len(d), step):
            moved = d[start:start + step][:, used]
            first = moved[:, corner[:, 0]]
            after = np.cross(edge_1 + (moved[:, corner[:, 1]] - first), edge_2 + (moved[:, corner[:, 2]] - first))
            turned = np.einsum("td,std->st", before, after) < 0
            counts[start:start + step] = turned.sum(axis=1)
            counts_within[start:start + step] = turned[:, subset].sum(axis=1)
    return counts if within is None else (counts, counts_within)


def largest_displacement_outside(deviations, on_face, face_size: float, moving=None) -> FloatArray:
    """(s,) float: per shape, the largest displacement of a vertex off the face, / face size.

    deviations : (s, n, 3) or (n, 3) float
    on_face    : (n,) bool the vertices of the face region
    moving     : (n,) bool, optional: the vertices any deviation moves (computed when None)
    """
    mask = np.asarray(on_face, dtype=bool)
    d = _batch(deviations, len(mask))
    out = np.zeros(len(d))
    moves = moving_vertices(d, len(mask)) if moving is None else np.asarray(moving, dtype=bool).reshape(len(mask))
    off = np.flatnonzero(~mask & moves)                             # still vertices add nothing
    step = _chunk(len(off))
    for start in range(0, len(d) if len(off) else 0, step):
        out[start:start + step] = np.linalg.norm(d[start:start + step][:, off], axis=2).max(axis=1)
    return out / float(face_size)


def mirror_pairs(symmetric_neutral, axis: int = 0, tolerance: float = 0.02) -> IntArray:
    """(n,) int: the mirror partner of every vertex of a left/right symmetric mesh (-1: none).

    symmetric_neutral : (n, 3) float  a symmetric shape (the template's source neutral), mirrored
                        by negating coordinate ``axis`` about its centre
    tolerance         : a partner farther than this fraction of the bounding-box diagonal: none
    """
    from scipy.spatial import cKDTree

    v = as_finite_points(symmetric_neutral, "symmetric_neutral")
    centre = 0.5 * (v[:, axis].min() + v[:, axis].max())
    mirrored = v.copy()
    mirrored[:, axis] = 2 * centre - v[:, axis]
    distance, index = cKDTree(v).query(mirrored, k=1)
    size = float(np.linalg.norm(np.ptp(v, axis=0)))
    return np.where(distance <= tolerance * size, index, -1).astype(np.int64)


def reflection(rotation, axis: int = 0) -> FloatArray:
    """(3, 3) float: the mirror of the template's ``axis`` carried into a frame rotated by ``rotation``."""
    r = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    flip = np.eye(3)
    flip[axis, axis] = -1.0
    return r @ flip @ r.T


def asymmetry(deviation, mirrored_deviation, pairs, mirror) -> float:
    """Relative left/right difference of two deviation fields on a mesh with mirror partners.

    ``mean |d_i - M m_pair(i)| / mean |d_i|`` over vertices with a partner: 0 for a perfectly
    symmetric expression (pass the same field twice) or for exactly mirrored L/R halves.
    deviation, mirrored_deviation : (n, 3) float
    pairs  : (n,) int mirror partner (-1: none)
    mirror : (3, 3) float the reflection in the deviations' frame
    """
    d = np.asarray(deviation, dtype=np.float64)
    m = np.asarray(mirrored_deviation, dtype=np.float64)
    ok = np.asarray(pairs) >= 0
    if not ok.any():
        return float("nan")
    diff = d[ok] - m[pairs[ok]] @ np.asarray(mirror).T
    size = np.linalg.norm(d[ok], axis=1).mean()
    return float(np.linalg.norm(diff, axis=1).mean() / size) if size > 0 else 0.0


def opening_gap(vertices, triangles, upper_triangles, lower_triangles, corners, columns: int = 24,
                central: float = 0.6, reference=None) -> float:
    """The visible gap between the two sides of an opening (lips or lids), seen from the front:
    the median over the central slices of :func:`opening_gap_profile` (0 when they touch)."""
    _, gaps = opening_gap_profile(vertices, triangles, upper_triangles, lower_triangles, corners, columns,
                                  central, reference)
    gaps = gaps[np.isfinite(gaps)]
    return float(np.median(gaps)) if len(gaps) else float("nan")


def opening_gap_profile(vertices, triangles, upper_triangles, lower_triangles, corners, columns: int = 24,
                        central: float = 0.6, reference=None) -> tuple[FloatArray, FloatArray]:
    """The visible gap between the two sides of an opening, slice by slice along it.

    The corner-to-corner line is cut into ``columns`` slices; in each slice of the central
    ``central`` fraction, the gap is the height (across the opening, in the plane facing
    forward) from the highest point of the lower side to the lowest point of the upper side,
    0 when they touch or overlap (NaN for a slice without both sides).
    returns : ((c,) float slice centres as fractions of the corner-to-corner width, (c,) float gaps)
    vertices        : (n, 3) float
    triangles       : (t, 3) int
    upper_triangles : (a,) int triangles of the upper lip/lid (near the opening)
    lower_triangles : (b,) int triangles of the lower lip/lid
    corners         : (2,) int the opening's two corner vertices
    reference       : (n, 3) float the pose that defines the directions (the neutral, so that a
                      shape is measured in the same frame as the neutral); default ``vertices``
    """
    from faceapp.core.geometry import triangle_normals

    v = as_finite_points(vertices, "vertices")
    r = v if reference is None else as_finite_points(reference, "reference")
    f = as_triangles(triangles, len(v), "triangles")
    upper_t = f[np.asarray(upper_triangles, dtype=np.int64)]
    lower_t = f[np.asarray(lower_triangles, dtype=np.int64)]
    a, b = r[int(corners[0])], r[int(corners[1])]
    axis = b - a
    width = float(np.linalg.norm(axis))
    edges = np.linspace(0.5 - central / 2, 0.5 + central / 2, columns + 1)
    centres = 0.5 * (edges[:-1] + edges[1:])
    if width == 0 or len(upper_t) == 0 or len(lower_t) == 0:
        return centres, np.full(columns, np.nan)
    axis /= width
    forward = triangle_normals(r, np.concatenate([upper_t, lower_t]), unit=False).sum(axis=0)
    forward -= (forward @ axis) * axis
    up = np.cross(forward, axis)
    up /= max(float(np.linalg.norm(up)), 1e-300)
    upper, lower = np.unique(upper_t), np.unique(lower_t)
    if (r[upper].mean(axis=0) - r[lower].mean(axis=0)) @ up < 0:
        up = -up
    a = v[int(corners[0])]
    # the surfaces, densely sampled (a few vertices per slice would overstate the gap)
    from faceapp.core.correspondence import surface_samples

    points_up = np.vstack([surface_samples(v, upper_t, count=256 * len(upper_t))[0], v[upper]])
    points_low = np.vstack([surface_samples(v, lower_t, count=256 * len(lower_t))[0], v[lower]])
    along_up, along_low = (points_up - a) @ axis / width, (points_low - a) @ axis / width
    height_up, height_low = (points_up - a) @ up, (points_low - a) @ up
    gaps = np.full(columns, np.nan)
    for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        u = (along_up >= lo) & (along_up < hi)
        w = (along_low >= lo) & (along_low < hi)
        if u.any() and w.any():
            gaps[k] = max(0.0, float(height_up[u].min() - height_low[w].max()))
    return centres, gaps
