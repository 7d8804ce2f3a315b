"""Landmarks read off a fitted template (issue 7): the geometric fallback and the check of a detection.

Arrays only. The template (``faceapp.io.template.Template``, passed in) is fitted to the target
with the registration machinery (:func:`faceapp.core.nonrigid.register_iter`: scaled ICP, the
global affine, a stiff non-rigid schedule on the coarse level) and the 44 landmarks are read off
the fitted template (``TemplateLevel.landmark_positions``), then snapped to the target surface.

Two starts:

- **from a detection** (:func:`landmark_fit`): the detector's landmarks, each pulling with the
  weight ``confidence**2`` (an unsure landmark hardly pulls; the surface and the template's
  shape place it). Measured over 21 faces (7 shared targets with hand-checked files, 14 ICT
  ground-truth cases): median of the per-face median errors 1.20% -> 0.93% of the face size,
  mean of the per-face maxima 4.7% -> 3.5% (the fit smooths the detector's jitter and replaces
  its outliers by positions consistent with the rest of the face).
- **from geometry alone** (:func:`geometric_landmark_fit`), when no view gives a confident face
  (stylised or non-human faces, partial point clouds) or the detector is off: the pose from
  :func:`faceapp.core.orientation.estimate_orientation` (symmetry plane, nose tip, up), the size
  from the head's width at the nose (:data:`WIDTH_PER_FACE_SIZE`), and no landmark term at all.
  When that fit is poor the estimated up is reversed and fitted too; the better fit
  (:func:`fit_score`) wins.

:func:`combine_landmarks` merges a detection with its fit: positions from the fit, confidence
from the detector's confidence and how well detector and fit agree (:data:`AGREEMENT_SCALE`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from faceapp.core.rigid import Similarity
from faceapp.core.steps import drain
from faceapp.core.types import FloatArray, as_finite_points

#: the fit's stiffness schedule: stiff steps only (a smooth, robust warp; the read-off
#: landmarks keep the template's layout), at most 6 iterations each, coarse level only.
#: Measured against (1000, 300, 100, 30, 10) x 10 on 8 faces: the same errors within
#: +-0.1 points of the face size (walt-head's median 1.25 -> 1.37%), half the iterations
FIT_STIFFNESS = (1000.0, 200.0, 40.0, 10.0)
FIT_ITERATIONS = 6
#: landmark weight of a fully confident detector landmark in the fit (times confidence**2).
#: Measured 0.5 / 1 / 2 on the 21 faces: median of medians 0.89 / 0.93 / 1.02%, the shared
#: targets' mean median 1.68 / 1.58 / 1.53%; 1 is the balance
FIT_LANDMARK_WEIGHT = 1.0
#: the fit's rest shape: the affine placement (``RegistrationOptions.rest_affine_fraction`` 1),
#: not the registration's adaptive blend toward the similarity. Measured (benchmarks/landmarks.py,
#: 14 ICT ground-truth cases / 6 human shared targets, mean of the per-face median errors):
#: adaptive 0.84 / 1.62%, affine 0.82 / 1.62% (face C's three cases 1.05-1.11 -> 0.91-0.96%,
#: the stretched cloud 1.65 -> 1.54%; the similarity, 0: stretched faces 0.76-0.84 -> 0.90-1.13%).
#: The fit follows the detector's landmarks with stiff steps, and the affine rest keeps the
#: proportions they give; every constant here was measured with it
FIT_REST_AFFINE_FRACTION = 1.0
#: the fit's coarse stage: the face mask (``RegistrationOptions.coarse_extent``), as every
#: constant here was measured with. The head level measured mixed (benchmarks/landmarks.py,
#: median landmark error %): face C's cases 0.96-0.99 -> 0.76, face B's 0.39-0.40 -> 0.58-0.60,
#: demosthenes 2.20 -> 2.04, walt-head 1.37 -> 1.18, male-head 1.37 -> 1.72, brucewick 3.3 -> 4.2
FIT_COARSE_EXTENT = "face"
#: the geometric start: face size (diagonal of the 44 landmarks' bounding box) per head width
#: at the nose-tip height (1-99 percentile extent across the symmetry plane, in a slab of 6% of
#: the object's size). Measured 0.76-0.97 on 7 shared heads and busts, 0.81-1.13 on ICT faces
#: (stretched ones at the ends): 0.92, and scaled ICP corrects the rest
WIDTH_PER_FACE_SIZE = 0.92
WIDTH_SLAB = 0.06
#: a geometric fit scoring at most this needs no second start (measured: 0.004-0.011 on human
#: heads and ICT faces from the right start, 0.015-0.031 from a wrong one or on cartoons)
GOOD_SCORE = 0.012
#: detector and fit disagreeing by this fraction of the face size lowers the confidence by e
#: (measured: disagreement < 2% -> detector error median 1.2%; 4-6% -> 12%)
AGREEMENT_SCALE = 0.03
#: confidence of a landmark placed by the fit alone, before its local fit residual and the
#: fit's plausibility
FIT_CONFIDENCE = 0.7
#: a fit whose :func:`fit_score` is this high has its fit-only landmarks' confidence lowered by e
SCORE_SCALE = 0.02
#: local residual (mean distance of the fitted template near a landmark to the target, fraction
#: of the face size) that lowers a fit-only landmark's confidence by e
RESIDUAL_SCALE = 0.01
#: template vertices within this fraction of the face size of a landmark make its neighbourhood
NEIGHBOURHOOD = 0.06

#: the nose tip is moved to the most protruding part of the nose: the target points within
#: NOSE_TIP_RADIUS (fraction of the face size) of the proposed tip, the mean of those within
#: NOSE_TIP_BAND of the highest along the face's forward direction, plus the template's own
#: offset of its nose-tip landmark from that point (0.56% of its face size). Measured on the
#: proposals of benchmarks/landmarks.py (nose-tip error, % of face size, median): 14 ground-truth
#: cases 0.72 -> 0.40, six shared scans 2.5 -> 1.3 (walt-head 4.4 -> 1.7, brucewick 4.1 -> 2.9,
#: demosthenes 1.9 -> 0.9; nefertiti 0.4 -> 0.8 and the rotated cloud 0.9 -> 1.3 worse). Band
#: 0.002 / 0.01: 0.55 / 0.58 on the ground truth; radius 0.08, or searching again around the
#: new point until it stays: walt-head 1.3, but the sheared, stretched cloud 2.2 -> 3.6
NOSE_TIP_RADIUS = 0.05
NOSE_TIP_BAND = 0.005
#: the template's forward direction (ICT: +Z forward, +Y up)
TEMPLATE_FORWARD = np.array([0.0, 0.0, 1.0])

SOURCE_DETECTOR = "detector"
SOURCE_FIT = "fit"
SOURCE_BOTH = "detector+fit"
SOURCE_GEOMETRY = "geometry"


@dataclass(frozen=True, eq=False)
class LandmarkFit:
    """Landmarks read off a template fitted to a target.

    positions  : (44, 3) float  on the target surface, template landmark order
    vertices   : (n, 3) float   the fitted coarse template
    residual   : (44,) float    mean distance of the fitted template around each landmark to the
                                target, fraction of the face size
    face_size  : float          diagonal of ``positions``' bounding box
    score      : float          lower is a better fit (see :func:`fit_score`)
    start      : Similarity     template -> target placement the fit started from
    label      : str            which start ("detection", "geometry", "geometry, up reversed")
    """

    positions: FloatArray
    vertices: FloatArray
    residual: FloatArray
    face_size: float
    score: float
    start: Similarity
    label: str = ""

    @property
    def confidence(self) -> FloatArray:
        """(44,) float: confidence of each landmark as placed by the fit alone:
        ``FIT_CONFIDENCE * exp(-(score / SCORE_SCALE)^2) * exp(-(residual / RESIDUAL_SCALE)^2)``."""
        plausibility = np.exp(-(self.score / SCORE_SCALE) ** 2)
        return FIT_CONFIDENCE * plausibility * np.exp(-(self.residual / RESIDUAL_SCALE) ** 2)


# ---------------------------------------------------------------------------- options
def fit_options(landmark_weight: float = FIT_LANDMARK_WEIGHT, base=None):
    """The :class:`faceapp.core.nonrigid.RegistrationOptions` of a landmark fit.

    landmark_weight : multiplier of every landmark's weight (0: the surface alone places the
                      template; the rigid and affine stages then ignore the landmarks too)
    base            : options to start from (default RegistrationOptions()); its
                      ``rest_affine_fraction`` is kept when set, else :data:`FIT_REST_AFFINE_FRACTION`
    """
    from faceapp.core.nonrigid import RegistrationOptions, ScheduleStep

    base = base or RegistrationOptions()
    schedule = tuple(ScheduleStep(s, landmark_weight, FIT_ITERATIONS) for s in FIT_STIFFNESS)
    # landmark_share must stay positive (the affine fit needs a weight); 1e-4 makes the
    # surface pairs carry the rigid and affine stages when there are no landmarks to trust
    share = base.landmark_share if landmark_weight > 0 else 1e-4
    rest = base.rest_affine_fraction if base.rest_affine_fraction is not None else FIT_REST_AFFINE_FRACTION
    return replace(base, coarse_schedule=schedule, dense=False, landmark_share=share, rest_affine_fraction=rest,
                   coarse_extent=FIT_COARSE_EXTENT)


# ---------------------------------------------------------------------------- geometry
def width_face_size(points, nose_tip, up, left) -> float:
    """Face size (landmark bounding-box diagonal) estimated from the head's width at the nose.

    points  : (m, 3) float  samples of the target surface
    nose_tip, up, left : (3,) float  from :func:`faceapp.core.orientation.estimate_orientation`
    """
    p = as_finite_points(points, "points")
    low, high = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)
    size = float(np.linalg.norm(high - low))
    rel = p - np.asarray(nose_tip, dtype=np.float64)
    slab = np.abs(rel @ np.asarray(up, dtype=np.float64)) < WIDTH_SLAB * size
    if slab.sum() < 10:
        return 0.5 * size
    across = rel[slab] @ np.asarray(left, dtype=np.float64)
    width = float(np.percentile(across, 99) - np.percentile(across, 1))
    return width / WIDTH_PER_FACE_SIZE if width > 0 else 0.5 * size


def pose_from_axes(left, up, forward, nose_tip, face_size: float, template_landmarks,
                   nose_index: int) -> Similarity:
    """The similarity placing the template (x: subject's left, y: up, z: forward) on a face.

    left, up, forward : (3,) float unit, right-handed (left = up x forward)
    nose_tip          : (3,) float  where the template's nose-tip landmark goes
    face_size         : float  the face's landmark bounding-box diagonal on the target
    template_landmarks: (44, 3) float  the template's own landmarks
    """
    rotation = np.stack([np.asarray(a, dtype=np.float64) for a in (left, up, forward)], axis=1)
    if np.linalg.det(rotation) < 0:
        raise ValueError("left, up, forward must be right-handed")
    lm = as_finite_points(template_landmarks, "template landmarks")
    scale = float(face_size) / float(np.linalg.norm(lm.max(axis=0) - lm.min(axis=0)))
    translation = np.asarray(nose_tip, dtype=np.float64) - scale * rotation @ lm[nose_index]
    return Similarity(scale=scale, rotation=rotation, translation=translation)


def geometric_starts(vertices, triangles, template, orientation=None) -> list[tuple[Similarity, str]]:
    """Candidate placements of the template from the target's geometry alone.

    vertices  : (n, 3) float; triangles (t, 3) int or None for a point cloud
    returns   : [(similarity, label)]: the estimated orientation, then its up reversed (the
                up estimate is the least certain step: a nose profile read upside down)
    """
    from faceapp.core.orientation import estimate_orientation, surface_samples

    if orientation is None:
        orientation = estimate_orientation(vertices, triangles)
    points = surface_samples(vertices, triangles, 20000)
    size = width_face_size(points, orientation.nose_tip, orientation.up, orientation.left)
    landmarks = template.coarse.landmark_positions()
    nose = template.landmark_names.index("nose_tip")
    o = orientation
    return [(pose_from_axes(o.left, o.up, o.forward, o.nose_tip, size, landmarks, nose), "geometry"),
            (pose_from_axes(-o.left, -o.up, o.forward, o.nose_tip, size, landmarks, nose), "geometry, up reversed")]


# ---------------------------------------------------------------------------- the fit
def fit_score(result, template, index) -> float:
    """How well a fit went, lower is better: mean distance of the fitted coarse template to the
    target (each capped at 5%) + 0.1 x the p95 of its non-affine deformation + 0.01 x the affine
    map's anisotropy (sum of |log stretch|), all as fractions of the face size.

    Measured on 11 faces fitted from their geometric start and from the reversed up: the
    reversed fit needs 1.1-4x the deformation and a more anisotropic affine map (its
    distance alone tied on the cartoon brucewick).
    """
    from faceapp.core.metrics import template_to_target_errors

    size = result.face_size
    distance, _ = template_to_target_errors(result.coarse, index)
    rest = result.affine.apply(np.asarray(template.coarse.neutral, dtype=np.float64))
    deformation = np.linalg.norm(result.coarse - rest, axis=1) / size
    stretch = result.affine.singular_values / result.similarity.scale
    return float(np.mean(np.minimum(distance / size, 0.05)) + 0.1 * np.percentile(deformation, 95)
                 + 0.01 * np.abs(np.log(stretch)).sum())


#: weight levels of the stand-in for per-landmark weights (see :func:`_repeated_landmarks`)
WEIGHT_LEVELS = 8


def _takes_landmark_weights() -> bool:
    import inspect

    from faceapp.core.nonrigid import register_iter

    return "landmark_weights" in inspect.signature(register_iter).parameters


def _repeated_landmarks(template, landmarks, weights):
    """A stand-in for per-landmark weights while ``register_iter`` takes none: each landmark
    repeated ``round(WEIGHT_LEVELS * w)`` times (a weight-0 one dropped), so with the schedule's
    landmark weights divided by WEIGHT_LEVELS every term carries its weight to 1/WEIGHT_LEVELS.
    Returns (template with the repeated landmark embedding, repeated landmarks, divisor)."""
    copies = np.rint(WEIGHT_LEVELS * np.clip(weights, 0.0, 1.0)).astype(np.int64)
    if np.count_nonzero(copies) < 4:                 # too few to place the template: all, equally
        copies = np.ones(len(weights), np.int64)
    rows = np.repeat(np.arange(len(weights)), copies)

    def level(lv):
        return replace(lv, landmark_triangles=lv.landmark_triangles[rows],
                       landmark_barycentric=lv.landmark_barycentric[rows])

    names = tuple(f"{template.landmark_names[r]}#{k}" for k, r in enumerate(rows))
    return (replace(template, coarse=level(template.coarse), dense=level(template.dense), landmark_names=names),
            landmarks[rows], float(WEIGHT_LEVELS))


def _register(index, landmarks, template, options, weights):
    from faceapp.core.nonrigid import ScheduleStep, register_iter

    if weights is None:
        generator = register_iter(index, landmarks, template, options)
    elif _takes_landmark_weights():
        generator = register_iter(index, landmarks, template, options, landmark_weights=weights)
    else:
        repeated, targets, divisor = _repeated_landmarks(template, landmarks, np.asarray(weights))
        schedule = tuple(ScheduleStep(s.stiffness, s.landmark_weight / divisor, s.max_iterations)
                         for s in options.coarse_schedule)
        generator = register_iter(index, targets, repeated, replace(options, coarse_schedule=schedule))
    return drain(generator)


def _neighbourhoods(template) -> tuple[np.ndarray, np.ndarray]:
    """(owner, vertex): coarse template vertices within NEIGHBOURHOOD of each landmark."""
    from scipy.spatial import cKDTree

    level = template.coarse
    landmarks = level.landmark_positions()
    size = float(np.linalg.norm(landmarks.max(axis=0) - landmarks.min(axis=0)))
    near = cKDTree(level.neutral).query_ball_point(landmarks, NEIGHBOURHOOD * size)
    owner = np.repeat(np.arange(len(near)), [len(n) for n in near])
    return owner, np.concatenate([np.asarray(n, dtype=np.int64) for n in near])


def landmark_fit(index, template, landmarks, weights=None, *, landmark_weight: float = FIT_LANDMARK_WEIGHT,
                 options=None, label: str = "detection") -> LandmarkFit:
    """Fit the template to the target pulled by ``landmarks`` and read the 44 off it.

    index     : faceapp.core.correspondence.SurfaceIndex of the target
    template  : faceapp.io.template.Template
    landmarks : (44, 3) float  landmark estimates on the target (template order); they set
                the start and pull with ``landmark_weight * weights``
    weights   : (44,) float in [0, 1] per landmark (e.g. confidence**2), None for all 1
    landmark_weight : 0 fits the surface alone (``landmarks`` only place the start)
    """
    from faceapp.core.metrics import template_to_target_errors

    lm = as_finite_points(landmarks, "landmarks")
    if lm.shape != (len(template.landmark_names), 3):
        raise ValueError(f"landmarks must have shape ({len(template.landmark_names)}, 3), got {lm.shape}")
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if weights.shape != (len(lm),) or not np.isfinite(weights).all() or (weights < 0).any():
            raise ValueError(f"weights must be {len(lm)} non-negative numbers")
    opts = options or fit_options(landmark_weight)
    result = _register(index, lm, template, opts, weights if landmark_weight > 0 else None)
    positions = index.closest(template.coarse.landmark_positions(result.coarse)).points
    distance, _ = template_to_target_errors(result.coarse, index)
    owner, vertex = _neighbourhoods(template)
    residual = np.bincount(owner, distance[vertex], minlength=len(lm)) / np.maximum(
        np.bincount(owner, minlength=len(lm)), 1)
    size = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    return LandmarkFit(positions=positions, vertices=result.coarse, residual=residual / result.face_size,
                       face_size=size, score=fit_score(result, template, index), start=result.similarity,
                       label=label)


def geometric_landmark_fit(index, vertices, triangles, template, orientation=None) -> LandmarkFit:
    """The 44 landmarks from geometry alone: the :func:`geometric_starts` placement fitted to the
    surface without landmarks, and when that fit is poor (score above :data:`GOOD_SCORE`) also
    the placement with the up reversed; the fit with the lower :func:`fit_score` wins.

    index     : SurfaceIndex of the target; vertices (n, 3), triangles (t, 3) or None: the target
    """
    reference = template.coarse.landmark_positions()
    best = None
    for start, label in geometric_starts(vertices, triangles, template, orientation):
        fit = landmark_fit(index, template, start.apply(reference), landmark_weight=0.0, label=label)
        if best is None or fit.score < best.score:
            best = fit
        if best.score <= GOOD_SCORE:
            break
    return best


# ---------------------------------------------------------------------------- combining
def most_protruding(points, centre, forward, radius: float, band: float) -> FloatArray | None:
    """(3,) float: the mean of the ``points`` (m, 3) within ``radius`` of ``centre`` (3,) that lie
    within ``band`` of the highest of them along the unit ``forward`` (3,); None when none is near."""
    p = as_finite_points(points, "points")
    near = p[np.linalg.norm(p - centre, axis=1) <= radius]
    if len(near) == 0:
        return None
    height = near @ forward
    return near[height >= height.max() - band].mean(axis=0)


def nose_tip_on_geometry(points, positions, template_positions, template_vertices, nose: int) -> FloatArray | None:
    """(3,) float: the proposed nose tip ``positions[nose]`` moved to the nose's most protruding
    part (:data:`NOSE_TIP_RADIUS`, :data:`NOSE_TIP_BAND`), or None when no target point is near.

    points             : (m, 3) float  the target's vertices (or cloud points)
    positions          : (44, 3) float the proposed landmarks (their similarity to the template's
                         gives the face's forward direction and scale)
    template_positions : (44, 3) float the template's landmarks; template_vertices (n, 3) its neutral
    The template's own nose-tip landmark lies a little off its most protruding point; that
    offset, carried by the similarity, is added (the result may lie just off the surface).
    """
    from faceapp.core.rigid import similarity_from_points

    tpl = as_finite_points(template_positions, "template landmarks")
    tpl_size = float(np.linalg.norm(np.ptp(tpl, axis=0)))
    tpl_tip = most_protruding(template_vertices, tpl[nose], TEMPLATE_FORWARD, NOSE_TIP_RADIUS * tpl_size,
                              NOSE_TIP_BAND * tpl_size)
    placed = as_finite_points(positions, "landmarks")
    similarity = similarity_from_points(tpl, placed)
    rotation = np.asarray(similarity.rotation)
    size = float(np.linalg.norm(np.ptp(placed, axis=0)))
    tip = most_protruding(points, placed[nose], rotation @ TEMPLATE_FORWARD, NOSE_TIP_RADIUS * size,
                          NOSE_TIP_BAND * size)
    if tip is None or tpl_tip is None:
        return None
    return tip + similarity.scale * (rotation @ (tpl[nose] - tpl_tip))


def combine_landmarks(detected, detected_confidence, fit: LandmarkFit) -> tuple[FloatArray, FloatArray, tuple]:
    """Merge detector landmarks with the fit they pulled: (positions (44, 3), confidence (44,), sources).

    Positions are the fit's (measured closer to the truth than the detector's on 18 of 21 faces).
    Confidence: ``a_eff * max(c_det, c_fit)`` with ``a = exp(-(d / AGREEMENT_SCALE)^2)`` for
    the detector-fit distance ``d`` (fraction of the face size) and ``a_eff = 1 - c_det (1 - a)``:
    a confident detector point the fit could not follow is flagged; an unsure one (hardly
    pulling) leaves the fit's own confidence. Source: "detector+fit" where the detector was
    confident (>= 0.5), "fit" where the fit placed the landmark.
    """
    detected = as_finite_points(detected, "detected landmarks")
    c_det = np.clip(np.asarray(detected_confidence, dtype=np.float64).reshape(-1), 0.0, 1.0)
    if detected.shape != fit.positions.shape or c_det.shape != (len(detected),):
        raise ValueError("detected landmarks, their confidence and the fit must have one row per landmark")
    apart = np.linalg.norm(detected - fit.positions, axis=1) / max(fit.face_size, 1e-300)
    agreement = np.exp(-(apart / AGREEMENT_SCALE) ** 2)
    effective = 1.0 - c_det * (1.0 - agreement)
    confidence = np.clip(effective * np.maximum(c_det, fit.confidence), 0.0, 1.0)
    sources = tuple(SOURCE_BOTH if c >= 0.5 else SOURCE_FIT for c in c_det)
    return fit.positions.copy(), confidence, sources
