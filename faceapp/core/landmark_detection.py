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


def back_project(view: OrthoView, points, depth, tolerance: float, expected=None) -> BackProjection:
    """Lift detector points to 3D through the depth buffer, an expected depth filling gaps.

    ``expected`` (world units along ``view.forward``, any offset) is the depth each point
    should have: by default the detector's own relative depth ``z * pixel_size``; better, the
    depth of a fitted face model (:func:`estimate_view` passes the posed canonical face). It
    is put on the buffer's scale by a robust line fit ``buffer = a * expected + b`` over the
    points whose pixel shows the surface (``a`` kept in [0.5, 2]); a point is visible when its
    buffer depth is within ``tolerance`` (world units) of that line, otherwise (background,
    or occluded by e.g. the nose in a turned view) it is placed at the line's depth.

    points   : (m, 3) float detector points (x, y pixels, z relative)
    depth    : (h, w) float depth buffer
    expected : (m,) float or None
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (m, 3), got {points.shape}")
    hit = sample_depth(depth, points[:, :2])
    z = points[:, 2] * view.pixel_size if expected is None else np.asarray(expected, dtype=np.float64)
    if z.shape != (len(points),):
        raise ValueError(f"expected must have shape ({len(points)},), got {z.shape}")
    has = np.isfinite(hit)
    if has.sum() < 3:
        predicted = np.full(len(points), view.distance) + z - float(np.mean(z))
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

    The centre is the middle of the 0.5-99.5 percentile box; the radius holds every vertex
    (the camera stays outside it); the framing radius is the 99th percentile of distances,
    so a few stray points (outliers of a scan) neither move nor shrink the object.
    """
    v = as_points(vertices, "vertices")
    finite = v[np.isfinite(v).all(axis=1)]
    if len(finite) == 0:
        raise ValueError("the target has no finite vertices")
    center = 0.5 * (np.percentile(finite, 0.5, axis=0) + np.percentile(finite, 99.5, axis=0))
    distance = np.linalg.norm(finite - center, axis=1)
    radius = float(distance.max())
    if radius <= 0:
        raise ValueError("the target has zero extent")
    return center, radius, float(max(np.percentile(distance, 99), 1e-3 * radius))


def candidate_views(vertices, min_angle_degrees: float = 20.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(forward, up) pairs of the view search: world axes first, then principal axes not near one.

    For each axis ``d`` (a candidate outward face normal; the camera looks along ``-d``) four
    up vectors 90 degrees apart from the same axis set. The list is ordered in rounds: first
    every direction with its most conventional up (+Y, then +Z, then +X), then the others,
    so a target in a usual orientation is found within the first few views.
    (Diagonals between world axes were tried for stylised heads turned 45 degrees: the
    detector's face presence stays low on them even frontally, so they only cost views.)
    """
    v = as_points(vertices, "vertices")
    centered = v - v.mean(axis=0)
    _, vectors = np.linalg.eigh(centered.T @ centered)
    chosen: list[np.ndarray] = []
    cos_limit = np.cos(np.radians(min_angle_degrees))
    views = []
    for axes in (np.eye(3), vectors.T[::-1]):
        rounds: list[list[tuple[np.ndarray, np.ndarray]]] = [[], [], [], []]
        for i in (2, 1, 0):  # world: faces along +-Z are the most common, then Z-up (+-Y)
            for sign in (1.0, -1.0):
                normal = sign * axes[i]
                if any(float(normal @ c) > cos_limit for c in chosen):
                    continue
                chosen.append(normal)
                ups = [sign_up * axes[j] for sign_up in (1.0, -1.0) for j in range(3) if j != i]
                # conventional first: the up most aligned with +Y, then +Z, then +X
                ups.sort(key=lambda u: (-round(float(u[1]), 6), -round(float(u[2]), 6), -round(float(u[0]), 6)))
                for k, up in enumerate(ups):
                    rounds[k].append((-normal, up))
        views.extend(view for round_views in rounds for view in round_views)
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
    model_residual : (p,) float distance of each point to the posed canonical face, as a
                                fraction of the face size (large on faces unlike a human one)
    """

    observation: Observation
    positions: np.ndarray
    normals: np.ndarray
    visible: np.ndarray
    pose: object
    frontality: float
    quality: float
    model_residual: np.ndarray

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
    # first pass: the detector's own depth tells which pixels show the point; then again with
    # the depth of the canonical face posed on that first estimate (the detector's z is only
    # loosely related to the real depth: correlation about 0.5 measured on rendered faces)
    lifted = back_project(view, points, observation.depth, tolerance)
    matches = surface.closest(lifted.positions)
    pose = face_pose(matches.points, canonical, np.where(lifted.visible, 1.0, 0.05))
    expected = view.project(pose.apply(canonical))[:, 2]
    lifted = back_project(view, points, observation.depth, tolerance, expected=expected)
    matches = surface.closest(lifted.positions)
    pose = face_pose(matches.points, canonical, np.where(lifted.visible, 1.0, 0.05))
    out_axis, _ = pose_axes(pose)
    frontality = float(-out_axis @ view.forward)
    size = float(np.linalg.norm(np.ptp(matches.points, axis=0)))
    residual = np.linalg.norm(matches.points - pose.apply(canonical), axis=1) / max(size, 1e-300)
    return ViewEstimate(observation=observation, positions=matches.points, normals=matches.normals,
                        visible=lifted.visible, pose=pose, frontality=frontality,
                        quality=float(observation.score * max(frontality, 0.0)), model_residual=residual)


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """The outcome of :func:`search_views`.

    estimate   : the view the landmarks are read from (its detector points, pose, view)
    positions  : (p, 3) float  detector points on the surface: the consensus of the kept view
                 and its jittered neighbours (the kept view's own points without them)
    normals    : (p, 3) float  unit target normals at ``positions``
    spread     : (p,) float    median distance of the views' points to the consensus, as a
                 fraction of the face size (0 without turned views; NaN when no turned view
                 confirmed the face)
    confidence : (p,) float in [0, 1] per detector point
    views      : number of views rendered
    refined    : whether the refined (face-normal) view was kept
    log        : one line per stage, for reports
    """

    estimate: ViewEstimate
    positions: np.ndarray
    normals: np.ndarray
    spread: np.ndarray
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


#: :func:`search_views`: the kept view turned over replaces it when it detects this many times
#: better (measured: 1.42 for a face with an open mouth found upside down; a face the detector
#: reads either way up scores alike)
UPSIDE_DOWN_MARGIN = 1.2


def search_views(observer: Observer, vertices, surface, canonical, *, size: int = 320,
                 min_quality: float = 0.3, try_quality: float = 0.1, good_enough: float = 0.6,
                 max_turn_degrees: float = 50.0, max_jump: float = 0.12, max_views: int = 60,
                 jitter_degrees: float = 10.0, jitter_views: int = 2,
                 search_size: int | None = None) -> DetectionResult:
    """Find the most frontal confident face view of a target and read the detector's points off it.

    1. whole-object views (:func:`candidate_views`: world axes, then principal axes, four up
       vectors each);
    2. every view whose detection reaches ``try_quality`` (detector score x frontality from
       the canonical-face pose; a face seen three-quarters scores low) is refined once
       (:func:`refine_estimate`): looking along the estimated face normal, roll corrected,
       zoomed onto the face;
    3. the search stops at the first refined view of ``good_enough`` quality, else keeps the
       best after all candidates (at most ``max_views`` renderings); the kept view is also
       observed upside down, and kept that way when it detects clearly better
       (:data:`UPSIDE_DOWN_MARGIN`; a face with an open mouth can be found upside down);
    4. the kept view and ``jitter_views`` views turned by ``jitter_degrees`` around it are
       merged (:func:`view_consensus`); their spread measures how well each point is
       determined (measured: 2 turned views, left and right, are as accurate as 4 and the
       merge itself changes the error little; its value is the agreement measure);
    5. per-point confidence (:func:`point_confidence`).

    observer  : view -> Observation or None (renders the target and runs the detector)
    vertices  : (n, 3) float the target's vertices (for framing and principal axes)
    surface   : SurfaceIndex of the target
    canonical : (p, 3) float the detector's canonical face
    size      : image size of the refined and consensus views (pixels)
    search_size : image size of the whole-object search views (default ``size``; the face
                detector sees 128 x 128 anyway, so smaller renders cost less for the same result)
    Raises NoFaceFoundError when no (refined) view reaches ``min_quality``.
    """
    canonical = as_points(canonical, "canonical")
    center, radius, frame_radius = frame_target(vertices)
    search_size = int(search_size or size)
    pixel = 2.2 * frame_radius / search_size
    distance = 1.5 * radius
    log: list[str] = []
    best: tuple[ViewEstimate, ViewEstimate | None] | None = None
    best_seen = None
    views = 0
    for forward, up in candidate_views(vertices):
        if views >= max_views:
            break
        view = OrthoView.looking(center, forward, up, pixel, search_size, distance)
        views += 1
        observation = observer(view)
        if observation is None:
            continue
        estimate = estimate_view(observation, surface, canonical)
        if best_seen is None or estimate.quality > best_seen.quality:
            best_seen = estimate
        if estimate.quality < try_quality:
            continue
        chosen, first, used, lines = refine_estimate(observer, estimate, surface, canonical, size,
                                                     max_turn_degrees=max_turn_degrees, max_jump=max_jump)
        views += used
        log.append(f"view {views}: score {estimate.observation.score:.3f} frontality {estimate.frontality:.3f}")
        log.extend(lines)
        if best is None or chosen.quality > best[0].quality:
            best = (chosen, first)
        if best[0].quality >= good_enough:
            break
    if best is not None and best[0].quality < min_quality:
        best = None
    if best is None:
        found = ("no face" if best_seen is None else
                 f"best face score {best_seen.observation.score:.2f}, frontality {best_seen.frontality:.2f}")
        raise NoFaceFoundError(f"no confident face in {views} rendered views ({found})")
    chosen, first = best
    # a face can be found upside down (an open mouth read as eyes): the kept view turned over
    # shows the face the right way up, which the detector then rates higher
    turned = observer(_turn_view(chosen.observation.view, chosen.observation.view.forward, np.pi))
    views += 1
    if turned is not None:
        other = estimate_view(turned, surface, canonical)
        if other.quality > UPSIDE_DOWN_MARGIN * chosen.quality:
            log.append(f"the view upside down scores higher ({other.observation.score:.3f}, frontality "
                       f"{other.frontality:.3f}): the face was found upside down; kept turned over")
            chosen, first = other, None
    log.append(f"kept: score {chosen.observation.score:.3f} frontality {chosen.frontality:.3f} after {views} views")
    positions, normals, spread, used = view_consensus(observer, chosen, surface, canonical, size,
                                                      angle_degrees=jitter_degrees, turns=jitter_views)
    views += used
    if used:
        agreeing = int(np.count_nonzero(np.isfinite(spread)))
        if agreeing:
            log.append(f"consensus of {used + 1} views: median spread {100 * float(np.nanmedian(spread)):.2f}% "
                       f"of face size ({agreeing} points seen in two or more)")
        else:
            log.append(f"consensus: none of the {used} turned views confirmed the face")
    confidence = point_confidence(chosen, spread if used else None, normals=normals)
    return DetectionResult(estimate=chosen, positions=positions, normals=normals, spread=spread,
                           confidence=confidence, views=views, refined=first is not None, log=tuple(log))


def view_consensus(observer: Observer, estimate: ViewEstimate, surface, canonical, size: int, *,
                   angle_degrees: float = 10.0, turns: int = 4):
    """Re-observe a kept view turned by ``angle_degrees`` left and right (``turns`` = 2), and
    up and down (``turns`` = 4), and merge.

    The detector's points move a little from view to view; the per-coordinate median of the
    views where a point is visible (the kept view always counts) averages that noise out,
    snapped back onto the surface. Views that find no face, or a face whose points jump by
    more than 10% of the face size, are left out.

    Returns ((p, 3) positions, (p, 3) normals, (p,) spread as a fraction of the face size,
    number of extra views rendered). ``angle_degrees = 0`` returns the kept view's own points.
    """
    points = [estimate.positions]
    visible = [np.ones(len(estimate.positions), bool)]
    used = 0
    if angle_degrees > 0:
        view = estimate.observation.view
        face_size = estimate.face_size
        for axis in (view.up, view.right)[:max(1, min(2, turns // 2))]:
            for sign in (1.0, -1.0):
                turned = _turn_view(view, axis, sign * np.radians(angle_degrees))
                used += 1
                observation = observer(turned)
                if observation is None:
                    continue
                other = estimate_view(observation, surface, canonical)
                jump = np.median(np.linalg.norm(other.positions - estimate.positions, axis=1)) / face_size
                if jump > 0.1:
                    continue
                points.append(other.positions)
                visible.append(other.visible)
    stack = np.stack(points)
    if len(points) == 1:
        # no turned view confirmed the face: the agreement is unknown (NaN), not perfect
        spread = np.full(len(estimate.positions), np.nan if used else 0.0)
        return estimate.positions, estimate.normals, spread, used
    # the kept view always counts; a turned view where the point's pixel shows something
    # else does not, unless no turned view sees it (then all views count)
    seen = np.stack(visible)
    seen[:, seen[1:].sum(axis=0) == 0] = True
    masked = np.where(seen[..., None], stack, np.nan)
    merged = np.nanmedian(masked, axis=0)
    matches = surface.closest(merged)
    spread = np.nanmedian(np.linalg.norm(masked - merged, axis=2), axis=0) / estimate.face_size
    return matches.points, matches.normals, spread, used


def _turn_view(view: OrthoView, axis, angle: float) -> OrthoView:
    """The view orbited about its centre by ``angle`` (radians) around ``axis``."""
    axis = _unit(axis)
    c, s = np.cos(angle), np.sin(angle)

    def rotate(vector):
        return vector * c + np.cross(axis, vector) * s + axis * float(axis @ vector) * (1 - c)

    return OrthoView.looking(view.center, rotate(view.forward), rotate(view.up), view.pixel_size,
                             view.width, view.distance)


def refine_estimate(observer: Observer, estimate: ViewEstimate, surface, canonical, size: int, *,
                    max_turn_degrees: float = 50.0, max_jump: float = 0.12):
    """Re-observe a detection along its own face normal, zoomed onto the face.

    Returns (kept estimate, the search estimate if the refined one was kept else None,
    renderings used, log lines). The refined view is rejected when it would turn more than
    ``max_turn_degrees`` from the search view, finds no face, detects clearly worse, or moves
    the points by more than ``max_jump`` (median, fraction of face size).
    """
    view = refined_view(estimate, size)
    turn = float(np.degrees(np.arccos(np.clip(view.forward @ estimate.observation.view.forward, -1, 1))))
    if turn > max_turn_degrees:
        return estimate, None, 0, [f"  refine: skipped (would turn {turn:.1f} deg)"]
    observation = observer(view)
    if observation is None:
        return estimate, None, 1, ["  refine: no face in the refined view"]
    second = estimate_view(observation, surface, canonical)
    jump = float(np.median(np.linalg.norm(second.positions - estimate.positions, axis=1))) / estimate.face_size
    line = (f"  refine: turned {turn:.1f} deg, score {second.observation.score:.3f} "
            f"frontality {second.frontality:.3f}, median move {100 * jump:.1f}% of face size")
    # a large move is a jump to another face-like region, even when the refined view scores
    # better (measured: a 34% jump to a face "seen" in the side of a rotated head, score 0.77)
    if second.quality >= 0.8 * estimate.quality and jump <= max_jump:
        return second, estimate, 1, [line]
    return estimate, None, 1, [line, "  refine: rejected (worse detection or large jump)"]


def point_confidence(estimate: ViewEstimate, spread=None, *, normals=None, spread_scale: float = 0.035,
                     residual_scale: float = 0.05) -> np.ndarray:
    """(p,) float in [0, 1]: how far each detector point can be trusted (below 0.5: check it).

    The product of
    - the face: ``(score x frontality - 0.3) / 0.5`` clipped to [0, 1] (a confident frontal
      detection gives 1; the rough detections of stylised faces, score ~0.5, about 0.4);
    - visibility: 0.7 when the point's pixel shows another surface or the background;
    - facing: ``|n . view| / 0.3`` clipped to [0.6, 1] (points on surfaces seen edge-on);
    - agreement between views: ``exp(-(spread / spread_scale)^2)`` when ``spread`` is given
      (1% of the face size -> 0.92, 3% -> 0.48; a point no second view confirmed (NaN) 0.37);
    - likeness to a human face: ``exp(-(max(r - 0.02, 0) / residual_scale)^2)`` with ``r`` the
      distance to the posed canonical face (human faces measure 1.5-3%, stylised ones 5-25%).
    Fractions are of the face size. ``normals`` (p, 3) override the estimate's own normals.
    """
    view = estimate.observation.view
    face = np.clip((estimate.observation.score * max(estimate.frontality, 0.0) - 0.3) / 0.5, 0.0, 1.0)
    normals = estimate.normals if normals is None else np.asarray(normals, dtype=np.float64)
    facing = np.clip(np.abs(normals @ view.forward) / 0.3, 0.6, 1.0)
    visibility = np.where(estimate.visible, 1.0, 0.7)
    likeness = np.exp(-(np.clip(estimate.model_residual - 0.02, 0.0, None) / residual_scale) ** 2)
    confidence = face * visibility * facing * likeness
    if spread is not None:
        spread = np.asarray(spread, dtype=np.float64)
        # NaN: seen in fewer than two views of the consensus (unconfirmed): as for a 3.5% spread
        agreement = np.where(np.isfinite(spread), np.exp(-(np.nan_to_num(spread) / spread_scale) ** 2), np.exp(-1.0))
        confidence = confidence * agreement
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
