"""How good a registration is: fit errors both ways, landmark residuals, flipped triangles.

Every summary is a fraction of the face size: the diagonal of the bounding box of the target's
44 landmarks (ADR 0001), so numbers compare across units and scanners.
"""

from __future__ import annotations

import numpy as np

from faceapp.core.types import BoolArray, FloatArray, as_finite_points, as_points, as_triangles


def face_size(landmarks) -> float:
    """Diagonal of the bounding box of the landmarks.

    landmarks : (k, 3) float
    """
    lm = as_finite_points(landmarks, "landmarks")
    if len(lm) == 0:
        raise ValueError("face_size needs at least one landmark")
    return float(np.linalg.norm(lm.max(axis=0) - lm.min(axis=0)))


def error_summary(errors, size: float) -> dict:
    """{"mean", "p95", "max"} of per-point ``errors`` (m,) as fractions of ``size``."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    if size <= 0:
        raise ValueError("size must be positive")
    if e.size == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(e.mean() / size), "p95": float(np.percentile(e, 95) / size), "max": float(e.max() / size)}


def template_to_target_errors(vertices, target_index) -> tuple[FloatArray, BoolArray]:
    """Distance of every conformed template vertex to the target surface, and which are covered.

    For a point cloud the distance is to the plane of the nearest point (its estimated normal),
    so the cloud's sampling density does not count as fitting error. A vertex is *covered* when
    its closest target point is not on the target's open boundary (the template may extend past
    a scan's edge; those vertices hang over it and are no fitting error).

    vertices     : (n, 3) float conformed template
    target_index : faceapp.core.correspondence.SurfaceIndex of the target
    returns      : ((n,) float distances, (n,) bool covered)
    """
    v = as_finite_points(vertices, "vertices")
    matches = target_index.closest(v)
    if target_index.is_points:
        errors = np.abs(np.einsum("ij,ij->i", v - matches.points, matches.normals))
    else:
        errors = matches.distances
    return errors, ~matches.on_boundary


def target_to_template_errors(target_points, vertices, triangles,
                              reach: float = np.inf) -> tuple[FloatArray, BoolArray]:
    """Distance of every target point to the conformed template surface, and which are covered.

    A target point is *covered* when its closest template point is not on the template's open
    boundary (rim, mouth, eyes) and lies within ``reach``: the target may extend far beyond the
    face (head, neck, a bust's chest), and those points are no fitting error. A point far below
    the chin can have its closest template point on an interior edge of the template (a ridge
    seen from afar), so the boundary test alone counts it; ``reach`` (the registration's longest
    accepted match) leaves it out. Summaries should use the covered points only.

    target_points : (m, 3) float
    vertices      : (n, 3) float conformed template; triangles (t, 3) int
    reach         : longest distance (target units) at which a target point counts as covered
    returns       : ((m,) float distances (inf for points more than twice ``reach`` away), (m,)
                    bool covered)
    """
    from faceapp.core.correspondence import SurfaceIndex

    index = SurfaceIndex(vertices, triangles)
    # the points beyond reach are not covered whatever their distance: not searched for (a 3M-vertex
    # bust is mostly beyond it), their distance is inf
    matches = index.closest(as_finite_points(target_points, "target points"),
                            search_radius=2.0 * reach if np.isfinite(reach) else None)
    return matches.distances, ~matches.on_boundary & (matches.distances <= reach)


def landmark_residuals(landmark_positions, target_landmarks, size: float | None = None) -> FloatArray:
    """(k,) float: distance of each template landmark to the target's (fraction of ``size`` if given)."""
    a = as_finite_points(landmark_positions, "landmark positions")
    b = as_finite_points(target_landmarks, "target landmarks")
    if a.shape != b.shape:
        raise ValueError(f"landmark arrays differ in shape: {a.shape} vs {b.shape}")
    d = np.linalg.norm(a - b, axis=1)
    return d / size if size else d


def correspondence_errors(vertices, true_vertices) -> FloatArray:
    """(n,) float: distance of every conformed vertex to its true position (ground-truth cases)."""
    a = as_finite_points(vertices, "vertices")
    b = as_finite_points(true_vertices, "true vertices")
    if a.shape != b.shape:
        raise ValueError(f"vertex arrays differ in shape: {a.shape} vs {b.shape}")
    return np.linalg.norm(a - b, axis=1)


def flipped_triangle_mask(rest_vertices, vertices, triangles) -> BoolArray:
    """(t,) bool: triangles whose normal turned by more than 90 degrees, or that collapsed.

    Definition: the global rotation of the deformation is removed first (the rotation of the
    Umeyama similarity from ``rest_vertices`` to ``vertices``), so a template that is merely
    placed upside down counts nothing; a triangle is flipped when its deformed normal has a
    negative dot product with its rotated rest normal, or when its deformed area is below
    1e-12 of the mean deformed area (a degenerate triangle has no orientation).

    rest_vertices : (n, 3) float  template before deformation (any placement)
    vertices      : (n, 3) float  deformed template
    triangles     : (t, 3) int
    """
    from faceapp.core.geometry import triangle_normals
    from faceapp.core.rigid import similarity_from_points

    rest = as_points(rest_vertices, "rest vertices")
    v = as_points(vertices, "vertices")
    if rest.shape != v.shape:
        raise ValueError(f"rest and deformed vertices differ in shape: {rest.shape} vs {v.shape}")
    f = as_triangles(triangles, len(v), "triangles")
    rotation = similarity_from_points(rest, v).rotation
    rest_normals = triangle_normals(rest, f, unit=False) @ rotation.T
    normals = triangle_normals(v, f, unit=False)
    area = np.linalg.norm(normals, axis=1)
    collapsed = area <= 1e-12 * max(float(area.mean()), 1e-300)
    return (np.einsum("ij,ij->i", rest_normals, normals) < 0) | collapsed


def flipped_triangles(rest_vertices, vertices, triangles) -> int:
    """Number of flipped or collapsed triangles (see :func:`flipped_triangle_mask`)."""
    return int(flipped_triangle_mask(rest_vertices, vertices, triangles).sum())
