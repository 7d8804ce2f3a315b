"""Automatic landmark proposal, the geometry half: views, back-projection, the view search.

Arrays only. The rendering and the 2D detector are injected (:class:`Observer`: view ->
:class:`Observation` or None), so the search runs on any renderer/detector pair and is
tested here with synthetic ones; ``faceapp.pipeline.propose`` plugs in the off-screen
pyvista renderer and the MediaPipe Face Mesh model.

Conventions: an :class:`OrthoView` is an orthographic camera; image pixels have x to the
right and y down, (0, 0) at the top-left corner of the image (pixel centres at +0.5), and
depth is the distance from the camera plane along ``forward``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from faceapp.core.types import as_points
from faceapp.errors import LandmarkError


def _unit(vector) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    length = np.linalg.norm(vector)
    if not np.isfinite(length) or length == 0:
        raise ValueError("zero or non-finite direction vector")
    return vector / length


@dataclass(frozen=True)
class OrthoView:
    """An orthographic camera looking along ``forward`` with ``up`` pointing up in the image.

    center     : (3,) float  the world point at the image centre
    forward    : (3,) float  unit viewing direction (from the camera into the scene)
    up         : (3,) float  unit, orthogonal to ``forward``
    pixel_size : float       world units per pixel
    width, height : int      image size in pixels
    distance   : float       camera plane to ``center`` along ``forward`` (> scene radius)
    """

    center: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    pixel_size: float
    width: int
    height: int
    distance: float

    @classmethod
    def looking(cls, center, forward, up, pixel_size: float, size: int, distance: float) -> "OrthoView":
        """A square view; ``up`` is made orthogonal to ``forward`` (it must not be parallel)."""
        forward = _unit(forward)
        up = np.asarray(up, dtype=np.float64)
        up = up - forward * float(up @ forward)
        return cls(center=np.asarray(center, dtype=np.float64).copy(), forward=forward, up=_unit(up),
                   pixel_size=float(pixel_size), width=int(size), height=int(size), distance=float(distance))

    @property
    def right(self) -> np.ndarray:
        """(3,) float: the image's +x direction in the world."""
        return np.cross(self.forward, self.up)

    @property
    def camera_position(self) -> np.ndarray:
        return self.center - self.distance * self.forward

    @property
    def clip(self) -> tuple[float, float]:
        """(near, far) depth range that holds everything within ``distance`` of the centre."""
        return 0.02 * self.distance, 1.98 * self.distance

    def project(self, points) -> np.ndarray:
        """(m, 3) float: image x, y (pixels) and depth of world points (m, 3)."""
        rel = as_points(points) - self.center
        x = self.width / 2.0 + rel @ self.right / self.pixel_size
        y = self.height / 2.0 - rel @ self.up / self.pixel_size
        return np.stack([x, y, rel @ self.forward + self.distance], axis=1)

    def unproject(self, pixels, depth) -> np.ndarray:
        """(m, 3) float world points of image positions (m, 2) at depths (m,)."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        return (self.center
                + np.outer((pixels[:, 0] - self.width / 2.0) * self.pixel_size, self.right)
                - np.outer((pixels[:, 1] - self.height / 2.0) * self.pixel_size, self.up)
                + np.outer(depth - self.distance, self.forward))


# ---------------------------------------------------------------------------- observations
@dataclass(frozen=True, eq=False)
class Observation:
    """What the 2D detector found in one rendered view.

    view   : the view rendered
    points : (p, 3) float  detector points: x, y image pixels, z relative depth in pixel scale
                           (smaller = nearer the camera; any offset)
    score  : float in [0, 1] the detector's confidence that this is a face
    depth  : (h, w) float  depth buffer of the rendering (NaN where nothing was drawn)
    """

    view: OrthoView
    points: np.ndarray
    score: float
    depth: np.ndarray


#: an observer renders a view and runs the detector on it: view -> Observation or None
Observer = Callable[[OrthoView], "Observation | None"]


def sample_depth(depth, pixels) -> np.ndarray:
    """(m,) float: the depth-buffer value under each image position (nearest pixel; NaN off-image).

    depth  : (h, w) float, NaN = background
    pixels : (m, 2) float image x, y
    """
    depth = np.asarray(depth, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    col = np.floor(pixels[:, 0]).astype(np.int64)
    row = np.floor(pixels[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full(len(pixels), np.nan)
    out[inside] = depth[row[inside], col[inside]]
    return out


@dataclass(frozen=True, eq=False)
class BackProjection:
    """2D detector points lifted to 3D in one view.

    positions : (m, 3) float  world points (on the rendered surface where visible)
    visible   : (m,) bool     the depth buffer agrees with the detector's own depth there
    residual  : (m,) float    |buffer depth - detector depth| in world units (inf: no surface)
    """

    positions: np.ndarray
    visible: np.ndarray
    residual: np.ndarray


def back_project(view: OrthoView, points, depth, tolerance: float) -> BackProjection:
    """Lift detector points to 3D through the depth buffer, the detector's depth filling gaps.

    The detector's relative depth ``z`` is put in world units by a robust line fit
    ``buffer = a * z * pixel_size + b`` over the points whose pixel shows the surface (``a``
    kept in [0.5, 2]); a point is visible when its buffer depth is within ``tolerance``
    (world units) of that line, otherwise (background, or occluded by e.g. the nose in a
    turned view) it is placed at the line's depth.

    points : (m, 3) float detector points (x, y pixels, z relative)
    depth  : (h, w) float depth buffer
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (m, 3), got {points.shape}")
    hit = sample_depth(depth, points[:, :2])
    z = points[:, 2] * view.pixel_size
    has = np.isfinite(hit)
    if has.sum() < 3:
        predicted = np.full(len(points), view.distance) + z
    else:
        a, b = _robust_line(z[has], hit[has], tolerance)
        predicted = a * z + b
    residual = np.where(has, np.abs(hit - predicted), np.inf)
    visible = residual <= tolerance
    used = np.where(visible, hit, predicted)
    return BackProjection(view.unproject(points[:, :2], used), visible, residual)


def _robust_line(x, y, tolerance: float, iterations: int = 4) -> tuple[float, float]:
    """``y ~ a x + b`` by iteratively trimmed least squares, slope clipped to [0.5, 2]."""
    keep = np.ones(len(x), bool)
    a, b = 1.0, float(np.median(y - x))
    for _ in range(iterations):
        if keep.sum() < 3:
            break
        xs, ys = x[keep], y[keep]
        var = float(np.var(xs))
        a = float(np.clip(np.cov(xs, ys, bias=True)[0, 1] / var, 0.5, 2.0)) if var > 0 else 1.0
        b = float(np.median(ys - a * xs))
        keep = np.abs(y - (a * x + b)) <= max(tolerance, 2.5 * float(np.median(np.abs(y - (a * x + b)))))
    return a, b


# ---------------------------------------------------------------------------- pose and views
def face_pose(positions, canonical, weights=None):
    """The similarity taking the detector's canonical face onto the observed 3D points.

    positions : (p, 3) float  back-projected detector points
    canonical : (p, 3) float  the detector's canonical face (Y up, +Z out of the face)
    weights   : (p,) float or None
    returns   : faceapp.core.rigid.Similarity (canonical -> world)
    """
    from faceapp.core.rigid import similarity_from_points

    return similarity_from_points(canonical, positions, weights)


def pose_axes(pose) -> tuple[np.ndarray, np.ndarray]:
    """(out of the face, up the face) unit world directions of a canonical -> world pose."""
    return pose.rotation @ np.array([0.0, 0.0, 1.0]), pose.rotation @ np.array([0.0, 1.0, 0.0])


def frame_target(vertices) -> tuple[np.ndarray, float, float]:
    """(center (3,), radius, framing radius) of a target for whole-object views.

    The radius holds every vertex (the camera stays outside it); the framing radius the
    99th percentile of distances, so a few stray points do not shrink the object to a dot.
    """
    v = as_points(vertices, "vertices")
    finite = v[np.isfinite(v).all(axis=1)]
    if len(finite) == 0:
        raise ValueError("the target has no finite vertices")
    center = 0.5 * (finite.min(axis=0) + finite.max(axis=0))
    distance = np.linalg.norm(finite - center, axis=1)
    radius = float(distance.max())
    if radius <= 0:
        raise ValueError("the target has zero extent")
    return center, radius, float(max(np.percentile(distance, 99), 1e-3 * radius))


def candidate_views(vertices, min_angle_degrees: float = 20.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(forward, up) pairs of the view search: world axes, then principal axes not already near one.

    For each axis ``d`` (the face's outward normal candidate; the camera looks along ``-d``)
    four up vectors 90 degrees apart, taken from the same axis set.
    """
    v = as_points(vertices, "vertices")
    centered = v - v.mean(axis=0)
    _, vectors = np.linalg.eigh(centered.T @ centered)
    sets = [np.eye(3), vectors.T[::-1]]
    chosen: list[np.ndarray] = []
    views = []
    cos_limit = np.cos(np.radians(min_angle_degrees))
    for axes in sets:
        for i in range(3):
            for sign in (1.0, -1.0):
                normal = sign * axes[i]
                if any(float(normal @ c) > cos_limit for c in chosen):
                    continue
                chosen.append(normal)
                others = [axes[j] for j in range(3) if j != i]
                for up in (others[0], others[1], -others[0], -others[1]):
                    views.append((-normal, up))
    return views


# ---------------------------------------------------------------------------- the search
class NoFaceFoundError(LandmarkError):
    """No rendered view of the target gave a confident face detection.

    The geometric fallback (template fit without landmarks, issue 7 item 3) is the seam
    for this case; until it exists the caller gets this error, never invented landmarks.
    """


@dataclass(frozen=True, eq=False)
class ViewEstimate:
    """The detector's points of one observation, in 3D on the target.

    observation : the view and the detector's 2D output
    positions   : (p, 3) float  on the target surface
    normals     : (p, 3) float  unit target normals there
    visible     : (p,) bool     the point's pixel shows it (not occluded, not background)
    pose        : Similarity    canonical face -> world
    frontality  : float         cosine between the face's outward axis and the view's
    quality     : float         score x max(frontality, 0): the view ranking
    """

    observation: Observation
    positions: np.ndarray
    normals: np.ndarray
    visible: np.ndarray
    pose: object
    frontality: float
    quality: float

    @property
    def face_size(self) -> float:
        """The face's size: bounding-box diagonal of the detector's points."""
        return float(np.linalg.norm(self.positions.max(axis=0) - self.positions.min(axis=0)))


def estimate_view(observation: Observation, surface, canonical, tolerance: float | None = None) -> ViewEstimate:
    """Back-project one observation onto ``surface`` and measure its pose and frontality.

    surface   : a :class:`faceapp.core.correspondence.SurfaceIndex` of the target
    canonical : (p, 3) float the detector's canonical face
    tolerance : depth agreement for visibility (world units); default 4% of the face's
                extent in the image
    """
    view, points = observation.view, np.asarray(observation.points, dtype=np.float64)
    if tolerance is None:
        extent = float(np.ptp(points[:, :2], axis=0).max()) * view.pixel_size
        tolerance = 0.04 * extent
    lifted = back_project(view, points, observation.depth, tolerance)
    matches = surface.closest(lifted.positions)
    weights = np.where(lifted.visible, 1.0, 0.05)
    pose = face_pose(matches.points, canonical, weights)
    out_axis, _ = pose_axes(pose)
    frontality = float(-out_axis @ view.forward)
    return ViewEstimate(observation=observation, positions=matches.points, normals=matches.normals,
                        visible=lifted.visible, pose=pose, frontality=frontality,
                        quality=float(observation.score * max(frontality, 0.0)))


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """The outcome of :func:`search_views`.

    estimate   : the view the landmarks are read from
    confidence : (p,) float in [0, 1] per detector point
    views      : number of views rendered
    refined    : whether the refined (face-normal) view was kept
    log        : one line per stage, for reports
    """

    estimate: ViewEstimate
    confidence: np.ndarray
    views: int
    refined: bool
    log: tuple[str, ...]


def refined_view(estimate: ViewEstimate, size: int, fill: float = 0.5) -> OrthoView:
    """The view along the face normal of ``estimate``, roll corrected, the face filling
    ``fill`` of the image width, centred on the face."""
    out_axis, up_axis = pose_axes(estimate.pose)
    center = estimate.positions.mean(axis=0)
    old = estimate.observation.view
    # the face's width across the new view
    right = np.cross(-out_axis, up_axis)
    extent = float(np.ptp(estimate.positions @ right))
    extent = max(extent, float(np.ptp(estimate.positions @ up_axis)))
    distance = old.distance + float(np.linalg.norm(center - old.center))
    return OrthoView.looking(center, -out_axis, up_axis, extent / (fill * size), size, distance)


def search_views(observer: Observer, vertices, surface, canonical, *, size: int = 320,
                 min_quality: float = 0.3, good_enough: float = 0.75, max_turn_degrees: float = 50.0,
                 max_jump: float = 0.08) -> DetectionResult:
    """Find the most frontal confident face view of a target and read the detector's points off it.

    1. whole-object views along the world axes (four up vectors each), then along principal
       axes unless a world-axis view already reached ``good_enough`` quality;
    2. the best view (detector score x frontality from the canonical-face pose) is refined
       once: looking along the estimated face normal, roll corrected, zoomed onto the face;
       the refined view is kept unless it turns more than ``max_turn_degrees`` away, detects
       worse, or moves the points by more than ``max_jump`` (median, fraction of face size);
    3. per-point confidence (see :func:`point_confidence`).

    observer  : view -> Observation or None (renders the target and runs the detector)
    vertices  : (n, 3) float the target's vertices (for framing and principal axes)
    surface   : SurfaceIndex of the target
    canonical : (p, 3) float the detector's canonical face
    Raises NoFaceFoundError when no view reaches ``min_quality``.
    """
    canonical = as_points(canonical, "canonical")
    center, radius, frame_radius = frame_target(vertices)
    pixel = 2.2 * frame_radius / size
    distance = 1.5 * radius
    log: list[str] = []
    best: ViewEstimate | None = None
    views = 0
    world = candidate_views(vertices)
    for index, (forward, up) in enumerate(world):
        if index == 24 and best is not None and best.quality >= good_enough:
            break  # the world axes found a clearly frontal face: skip the principal axes
        view = OrthoView.looking(center, forward, up, pixel, size, distance)
        views += 1
        observation = observer(view)
        if observation is None:
            continue
        estimate = estimate_view(observation, surface, canonical)
        if best is None or estimate.quality > best.quality:
            best = estimate
    if best is None or best.quality < min_quality:
        found = "no face" if best is None else f"best face score {best.observation.score:.2f}, frontality {best.frontality:.2f}"
        raise NoFaceFoundError(f"no confident face in {views} rendered views ({found})")
    log.append(f"search: {views} views, best score {best.observation.score:.3f} frontality {best.frontality:.3f}")

    # refine along the face normal
    first = best
    view = refined_view(first, size)
    turn = float(np.degrees(np.arccos(np.clip(-view.forward @ -first.observation.view.forward, -1, 1))))
    refined = False
    chosen = first
    if turn <= max_turn_degrees:
        views += 1
        observation = observer(view)
        if observation is not None:
            second = estimate_view(observation, surface, canonical)
            jump = float(np.median(np.linalg.norm(second.positions - first.positions, axis=1))) / first.face_size
            log.append(f"refine: turned {turn:.1f} deg, score {second.observation.score:.3f} "
                       f"frontality {second.frontality:.3f}, median move {100 * jump:.1f}% of face size")
            if second.quality >= 0.8 * first.quality and jump <= max_jump:
                chosen, refined = second, True
            else:
                log.append("refine: rejected (worse detection or large jump); kept the search view")
        else:
            log.append("refine: no face in the refined view; kept the search view")
    else:
        log.append(f"refine: skipped (would turn {turn:.1f} deg)")
    confidence = point_confidence(chosen, first if refined else None)
    return DetectionResult(estimate=chosen, confidence=confidence, views=views, refined=refined, log=tuple(log))


def point_confidence(estimate: ViewEstimate, other: ViewEstimate | None = None,
                     agreement_scale: float = 0.04) -> np.ndarray:
    """(p,) float in [0, 1]: how far each detector point can be trusted.

    detector score x view frontality x visibility (0.3 when its pixel shows something else)
    x surface facing (the surface normal against the view; grazing points are unreliable)
    x agreement with a second view (``exp(-(d / (agreement_scale * face size))^2)``), when given.
    """
    view = estimate.observation.view
    facing = np.abs(estimate.normals @ view.forward)
    facing = np.clip(facing / 0.4, 0.2, 1.0)
    visibility = np.where(estimate.visible, 1.0, 0.3)
    confidence = estimate.observation.score * np.clip(estimate.frontality, 0.0, 1.0) * visibility * facing
    if other is not None:
        moved = np.linalg.norm(estimate.positions - other.positions, axis=1) / estimate.face_size
        confidence = confidence * np.exp(-(moved / agreement_scale) ** 2)
    return np.clip(confidence, 0.0, 1.0)


def map_landmarks(points, indices, weights) -> np.ndarray:
    """(l, d) float: landmarks as weighted combinations of detector points.

    points  : (p, d) float  detector points (3D positions, or any per-point values)
    indices : (l, k) int    detector points of each landmark
    weights : (l, k) float  their weights (rows sum to 1)
    """
    points = np.asarray(points, dtype=np.float64)
    indices = np.asarray(indices, dtype=np.int64)
    weights = np.asarray(weights, dtype=np.float64)
    if indices.shape != weights.shape or indices.ndim != 2:
        raise ValueError(f"indices and weights must be (l, k) arrays of one shape, got {indices.shape}, {weights.shape}")
    if indices.size and (indices.min() < 0 or indices.max() >= len(points)):
        raise ValueError(f"landmark map index out of range [0, {len(points)})")
    return np.einsum("lk,lk...->l...", weights, points[indices])
