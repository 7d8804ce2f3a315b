"""Likely up and forward axes of a face or head mesh (or point cloud), from its geometry alone.

The heuristic, in three steps (all lengths are fractions of the object's size, so units do
not matter; every step is invariant to rotations of the input):

1. **Left/right: bilateral symmetry.** A face is close to mirror symmetric. Each of the
   three coordinate axes and the three principal axes is tried as the normal of a mirror
   plane through the centroid; the one whose reflection lands closest to the surface wins,
   and a few mirror-ICP steps (pair each point with the nearest point to its reflection,
   refit the plane to the pairs) refine the plane for tilted inputs.
2. **Forward: the nose.** Within the symmetry plane, 24 directions are tried. For each,
   the surface is cut into slices across it and, slice by slice, the midline (points near
   the plane) is compared with the surface a little to each side. Only the nose, and to a
   lesser extent the brow and lips, stick out of the midline well beyond the surface beside
   them; a cranium, a chin, a neck cut or a chest do not. The direction of the largest
   such protrusion is forward, and its place is the nose tip.
3. **Up: the nose's profile.** Seen from the side, the nose rises gently to the brow (the
   long dorsum) and drops sharply under its tip to the lip; further away, the forehead stays
   near the front, while below the chin the neck recedes (or the mesh ends). The side of the
   nose tip where the midline profile recedes less is up.

Each answer comes with a confidence in [0, 1] (the margin of its evidence over the
alternative) and is snapped to the nearest signed coordinate axis ("+Y", "-Z"...) with the
angle between the estimate and that axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from faceapp.core.types import FloatArray, as_points

AXIS_NAMES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
_AXIS_VECTORS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)

#: Relative to the object's size: slice width, half-width of the midline slab, lateral
#: offsets where the surface beside the midline is sampled.
SLAB = 0.012
BULGE_RADII = (0.04, 0.07, 0.10)
#: the midline profile: slice height, slab half-width, slices searched on each side of the tip
PROFILE_BIN = 0.01
PROFILE_SLAB = 0.005
PROFILE_REACH = 8
PROFILE_SAMPLES = 200000


@dataclass(frozen=True, eq=False)
class Orientation:
    """Estimated orientation of a face.

    up, forward, left : (3,) float unit vectors (left is the subject's left = up x forward)
    up_axis, forward_axis : nearest signed coordinate axis, e.g. "+Y", "-Z"
    up_confidence, forward_confidence : in [0, 1]
    up_angle, forward_angle : degrees between the estimate and its snapped axis
    symmetry_error : mean mirror mismatch as a fraction of the object's size
    nose_tip : (3,) float the most protruding midline point
    """

    up: FloatArray
    forward: FloatArray
    left: FloatArray
    up_axis: str
    forward_axis: str
    up_confidence: float
    forward_confidence: float
    up_angle: float
    forward_angle: float
    symmetry_error: float
    nose_tip: FloatArray

    def as_dict(self) -> dict:
        return {
            "up": self.up_axis, "forward": self.forward_axis,
            "up_confidence": round(self.up_confidence, 3), "forward_confidence": round(self.forward_confidence, 3),
            "up_vector": [round(float(x), 4) for x in self.up],
            "forward_vector": [round(float(x), 4) for x in self.forward],
            "up_angle_to_axis": round(self.up_angle, 1), "forward_angle_to_axis": round(self.forward_angle, 1),
            "symmetry_error": round(self.symmetry_error, 4),
        }


def surface_samples(vertices, triangles=None, count: int = 20000, seed: int = 0) -> FloatArray:
    """(m, 3) float: area-uniform random points on the triangles (or a subset of the points).

    vertices  : (n, 3) float
    triangles : (t, 3) int or None for a point cloud
    """
    v = as_points(vertices, "vertices")
    rng = np.random.default_rng(seed)
    if triangles is None or len(triangles) == 0:
        return v if len(v) <= count else v[rng.choice(len(v), count, replace=False)]
    f = np.asarray(triangles, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        return v if len(v) <= count else v[rng.choice(len(v), count, replace=False)]
    chosen = rng.choice(len(f), count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    a, b, c = v[f[chosen, 0]], v[f[chosen, 1]], v[f[chosen, 2]]
    return a + r1[:, None] * (b - a) + r2[:, None] * (c - a)


def _mirror_error(points: FloatArray, tree, centre, normal, size: float) -> float:
    offset = (points - centre) @ normal
    reflected = points - 2.0 * offset[:, None] * normal
    distance, _ = tree.query(reflected)
    return float(np.mean(distance) / size)


def symmetry_plane(points: FloatArray, size: float, iterations: int = 8) -> tuple[FloatArray, FloatArray, float]:
    """(centre (3,), unit normal (3,), mean mirror error / size) of the best mirror plane.

    points : (m, 3) float samples of the surface
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    centre = points.mean(axis=0)
    _, _, principal = np.linalg.svd(points - centre, full_matrices=False)
    candidates = np.vstack([np.eye(3), principal])
    errors = [_mirror_error(points, tree, centre, n, size) for n in candidates]
    normal = candidates[int(np.argmin(errors))]
    for _ in range(iterations):  # mirror ICP: pairs (p, nearest to the reflection of p)
        offset = (points - centre) @ normal
        reflected = points - 2.0 * offset[:, None] * normal
        distance, index = tree.query(reflected)
        keep = distance < np.percentile(distance, 80)
        partner = points[index[keep]]
        chord = points[keep] - partner
        chord *= np.where(chord @ normal < 0, -1.0, 1.0)[:, None]
        long_enough = np.linalg.norm(chord, axis=1) > 0.02 * size
        if long_enough.sum() < 10:
            break
        new_normal = chord[long_enough].sum(axis=0)
        new_normal /= np.linalg.norm(new_normal)
        centre = 0.5 * (points[keep] + partner).mean(axis=0)
        if np.dot(new_normal, normal) > 1 - 1e-10:
            normal = new_normal
            break
        normal = new_normal
    return centre, normal, _mirror_error(points, tree, centre, normal, size)


def midline_bulges(points: FloatArray, centre, normal, size: float,
                   radii=BULGE_RADII) -> tuple[FloatArray, FloatArray]:
    """Convex bumps of the surface on the symmetry plane (the nose is the largest).

    For each sample p near the plane and each radius R, the offset of p from the mean of the
    samples within R, along p's (unsigned, PCA) normal, over R: a multi-scale mean curvature
    that ignores the tangential offset of points on an open boundary.

    points : (m, 3) float surface samples
    returns (k, 3) midline points and (k, 4) [score, unit outward direction (3)]
    """
    from scipy.spatial import cKDTree

    near = np.abs((points - centre) @ normal) < SLAB * size
    mid = points[near]
    if len(mid) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    tree = cKDTree(points)
    _, index = tree.query(mid, k=min(16, len(points)))
    local = points[index] - points[index].mean(axis=1, keepdims=True)
    mid_normals = np.linalg.eigh(np.einsum("mki,mkj->mij", local, local))[1][:, :, 0]
    score = np.zeros(len(mid))
    outward = np.zeros((len(mid), 3))
    for radius in radii:
        neighbourhoods = tree.query_ball_point(mid, radius * size)
        counts = np.array([len(n) for n in neighbourhoods])
        flat = np.concatenate(neighbourhoods).astype(np.int64)
        owner = np.repeat(np.arange(len(mid)), counts)
        sums = np.zeros((len(mid), 3))
        np.add.at(sums, owner, points[flat])
        offset = mid - sums / counts[:, None]
        along = np.einsum("ij,ij->i", offset, mid_normals)
        score += np.abs(along) / (radius * size)
        outward += mid_normals * along[:, None]
    length = np.linalg.norm(outward, axis=1, keepdims=True)
    outward /= np.where(length > 0, length, 1.0)
    return mid, np.hstack([(score / len(radii))[:, None], outward])


def nose_profile_valleys(points: FloatArray, centre, normal, tip, forward, up, size: float) -> tuple[float, float]:
    """(strongest concave corner of the midline profile just above the tip, just below it).

    The profile is the front-most depth along ``forward`` of the points near the symmetry
    plane, per slice of PROFILE_BIN along ``up``; a concave corner is a positive second
    difference (unchanged by a small tilt of ``forward``). Under a nose the profile turns
    sharply into the upper lip (the subnasale) within a few slices; above it the dorsum runs
    straight to the brow.
    """
    near = np.abs((points - centre) @ normal) < PROFILE_SLAB * size
    offset = points[near] - tip
    height = np.floor(offset @ up / (PROFILE_BIN * size) + 0.5).astype(np.int64)
    depth = offset @ forward
    reach = PROFILE_REACH + 1
    inside = np.abs(height) <= reach
    profile = np.full(2 * reach + 1, -np.inf)
    np.maximum.at(profile, height[inside] + reach, depth[inside])
    filled = np.isfinite(profile)
    if filled.sum() < 5:
        return 0.0, 0.0
    index = np.arange(len(profile))
    profile = np.interp(index, index[filled], profile[filled])
    curvature = (profile[:-2] + profile[2:] - 2 * profile[1:-1]) / size  # at bins -reach+1 .. reach-1
    centre_index = reach - 1
    above = curvature[centre_index + 1:centre_index + 1 + PROFILE_REACH]
    below = curvature[max(centre_index - PROFILE_REACH, 0):centre_index][::-1]
    return float(max(above.max(initial=0.0), 0.0)), float(max(below.max(initial=0.0), 0.0))


def snap_to_axis(vector) -> tuple[str, float]:
    """(nearest signed coordinate axis name, angle in degrees to it)."""
    vector = np.asarray(vector, dtype=np.float64)
    dots = _AXIS_VECTORS @ (vector / np.linalg.norm(vector))
    k = int(np.argmax(dots))
    return AXIS_NAMES[k], float(np.degrees(np.arccos(np.clip(dots[k], -1.0, 1.0))))


def estimate_orientation(vertices, triangles=None, samples: int = 12000, seed: int = 0) -> Orientation:
    """Likely up and forward directions of a face/head (see the module docstring).

    vertices  : (n, 3) float
    triangles : (t, 3) int, or None for a point cloud
    """
    v = as_points(vertices, "vertices")
    if len(v) < 10:
        raise ValueError("need at least 10 points to estimate an orientation")
    points = surface_samples(v, triangles, samples, seed)
    low, high = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    size = float(np.linalg.norm(high - low)) or 1.0
    centre, normal, symmetry_error = symmetry_plane(points, size)
    tips, bulges = midline_bulges(points, centre, normal, size)
    if len(tips) == 0:
        raise ValueError("no surface near the symmetry plane")
    best = int(np.argmax(bulges[:, 0]))
    bulge = bulges[best, 1:] - normal * (bulges[best, 1:] @ normal)
    bulge /= np.linalg.norm(bulge)
    # confidence: the best bulge against the best one pointing elsewhere (more than 60 degrees away)
    directions = bulges[:, 1:] - np.outer(bulges[:, 1:] @ normal, normal)
    directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    elsewhere = directions @ bulge < 0.5
    rival = float(bulges[elsewhere, 0].max()) if elsewhere.any() else 0.0
    forward_confidence = float(np.clip(1.0 - rival / bulges[best, 0], 0.0, 1.0)) if bulges[best, 0] > 0 else 0.0
    forward = bulge
    across = np.cross(normal, forward)
    dense = surface_samples(v, triangles, PROFILE_SAMPLES, seed + 1) if triangles is not None and len(triangles) else points
    above, below = nose_profile_valleys(dense, centre, normal, tips[best], forward, across, size)
    up = across if above < below else -across
    up_confidence = float(abs(below - above) / max(below + above, 1e-12))
    left = np.cross(up, forward)
    nose = tips[best]
    up_axis, up_angle = snap_to_axis(up)
    forward_axis, forward_angle = snap_to_axis(forward)
    return Orientation(up=up, forward=forward, left=left, up_axis=up_axis, forward_axis=forward_axis,
                       up_confidence=up_confidence, forward_confidence=forward_confidence,
                       up_angle=up_angle, forward_angle=forward_angle, symmetry_error=symmetry_error,
                       nose_tip=nose)
