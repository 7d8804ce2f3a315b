"""The target's own expression, read off its landmarks, as the registration's rest shape.

People are scanned with parted lips, a slight smile or half-closed eyes, and game heads are
often modelled with the mouth a little open. Fitted from the neutral template, such a face's
mouth corners, chin and lids slide: the smoothness holds the template to a neutral mouth while
the landmarks pull it open (ground truth, jawOpen 0.6: correspondence p95 2.1-2.8% of the face
size against 0.6-0.8% neutral).

:func:`estimate_rest_expression` finds the weights of a few of the template's own expression
shapes (:data:`REST_SHAPES`: the jaw, the smile, the blinks, the lip funnel and pucker) that
best explain the target's landmarks beyond a similarity: alternately the similarity of the
posed template's landmarks onto the target's, and the bounded (0-1), lightly damped least
squares of the weights on the landmarks brought back to the template's frame. It is used only
when it explains a good part of the landmarks' departure from the neutral template
(:data:`MAX_RESIDUAL_RATIO`): a neutral face's own shape reads as a trace of a smile or a
pucker, which fitted as the rest made neutral faces fit worse. :func:`posed_template` then gives the template with those shapes applied on every level (the
head level, which has no shapes, gets the coarse level's deviation extended smoothly over it),
and the registration fits that posed template instead of the neutral one
(:attr:`faceapp.core.nonrigid.RegistrationOptions.expression_rest`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from faceapp.core.types import FloatArray, as_finite_points

#: the template shapes a rest expression is made of (what scans and sculpts are found with)
REST_SHAPES = ("jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R", "mouthFunnel", "mouthPucker")
#: the weights' damping: a weight of 1 costs as much as one landmark coordinate this far off
#: (fraction of the template's face size)
REST_DAMPING = 0.022
#: weights below this are left out (identity differences read as a trace of an expression)
MIN_REST_WEIGHT = 0.05
#: the expression is used only when it leaves at most this fraction of the landmarks' RMS
#: departure from the similarity-placed neutral template (ground truth: neutral faces 0.75-1.0,
#: their shape alone reads as a trace of a smile or pucker; jawOpen 0.4 or a jaw rotated 8
#: degrees 0.29-0.51)
MAX_RESIDUAL_RATIO = 0.7
#: similarity / weights alternations
REST_ROUNDS = 4


@dataclass(frozen=True)
class RestExpression:
    """The target's own expression read off its landmarks.

    weights        : {shape: weight in [0, 1]} the best fit (weights under :data:`MIN_REST_WEIGHT`
                     left out)
    residual_ratio : RMS landmark residual beyond a similarity with the expression / without it
    applied        : the expression explains enough (``residual_ratio <=`` :data:`MAX_RESIDUAL_RATIO`)
                     to be the registration's rest
    """

    weights: dict
    residual_ratio: float

    @property
    def applied(self) -> bool:
        return bool(self.weights) and self.residual_ratio <= MAX_RESIDUAL_RATIO

    def as_json(self) -> dict:
        return {"weights": dict(self.weights), "residual_ratio": round(self.residual_ratio, 3),
                "applied": self.applied}


def estimate_rest_expression(level, target_landmarks, landmark_weights=None, shapes=REST_SHAPES,
                             damping: float = REST_DAMPING, rounds: int = REST_ROUNDS) -> RestExpression:
    """The target's own expression, from its landmarks (:class:`RestExpression`).

    level            : a template level with shapes (``landmark_positions``, ``shape_names``,
                       ``deviations``, ``neutral``)
    target_landmarks : (44, 3) float in the template's landmark order, any units and pose
    landmark_weights : (44,) float >= 0, or None (all 1)
    """
    from scipy.optimize import lsq_linear

    landmarks = as_finite_points(target_landmarks, "target landmarks")
    names = list(level.shape_names)
    shapes = tuple(s for s in shapes if s in names)
    base = level.landmark_positions()
    if landmarks.shape != base.shape:
        raise ValueError(f"expected {len(base)} target landmarks, got {len(landmarks)}")
    if not shapes:
        return RestExpression({}, 1.0)
    neutral = np.asarray(level.neutral, dtype=np.float64)
    moves = np.stack([level.landmark_positions(neutral + np.asarray(level.deviations[names.index(s)]))
                      - base for s in shapes])                                   # (k, 44, 3)
    rows = np.sqrt(np.ones(len(base)) if landmark_weights is None
                   else np.asarray(landmark_weights, dtype=np.float64).reshape(-1))
    size = float(np.linalg.norm(np.ptp(base, axis=0)))
    system = np.vstack([(moves * rows[None, :, None]).reshape(len(shapes), -1).T,
                        damping * size * np.eye(len(shapes))])
    weights = np.zeros(len(shapes))
    for _ in range(rounds):
        back = _in_template_frame(base + np.einsum("k,kld->ld", weights, moves), landmarks, landmark_weights)
        residual = np.concatenate([((back - base) * rows[:, None]).ravel(), np.zeros(len(shapes))])
        weights = lsq_linear(system, residual, bounds=(0.0, 1.0)).x

    def rms(expression_weights):
        posed = base + np.einsum("k,kld->ld", expression_weights, moves)
        gap = (_in_template_frame(posed, landmarks, landmark_weights) - posed) * rows[:, None]
        return float(np.sqrt(np.mean(np.sum(gap * gap, axis=1))))

    before = rms(np.zeros(len(shapes)))
    ratio = rms(weights) / before if before > 0 else 1.0
    return RestExpression({s: round(float(w), 3) for s, w in zip(shapes, weights) if w >= MIN_REST_WEIGHT}, ratio)


def _in_template_frame(template_points, landmarks, landmark_weights) -> FloatArray:
    """(k, 3) float: ``landmarks`` taken back to the template's frame by the inverse of the best
    similarity of ``template_points`` onto them."""
    from faceapp.core.rigid import similarity_from_points

    similarity = similarity_from_points(template_points, landmarks, landmark_weights)
    return (landmarks - similarity.translation) @ similarity.rotation / similarity.scale


def posed_template(template, weights: dict):
    """The template with ``weights`` ({shape: weight}) of its shapes applied to every level's
    neutral (a new template; the input is unchanged). The head level gets the coarse level's
    deviation, extended smoothly over the rest of the head (:func:`_head_deviation`)."""
    if not weights:
        return template
    levels = {name: replace(getattr(template, name), neutral=posed_neutral(getattr(template, name), weights))
              for name in ("coarse", "dense")}
    head = getattr(template, "head", None)
    if head is not None and template.head_to_coarse is not None:
        deviation = _head_deviation(template, levels["coarse"].neutral - np.asarray(template.coarse.neutral))
        levels["head"] = replace(head, neutral=np.asarray(head.neutral, dtype=np.float64) + deviation)
    return replace(template, **levels)


def applied_weights(rest) -> dict:
    """{shape: weight} the registration posed the template with ({} when it fitted the neutral):
    ``rest`` is a :class:`RestExpression`, its :meth:`RestExpression.as_json` dict (a report's
    ``registration.rest_expression``) or None."""
    if rest is None:
        return {}
    if isinstance(rest, RestExpression):
        return dict(rest.weights) if rest.applied else {}
    return dict(rest.get("weights") or {}) if rest.get("applied") else {}


def rest_template(template, rest):
    """The template a registration fitted: posed like the target when ``rest`` (see
    :func:`applied_weights`) was applied, else the template itself."""
    return posed_template(template, applied_weights(rest))


def posed_neutral(level, weights: dict) -> FloatArray:
    """(n, 3) float: one level's neutral with ``weights`` ({shape: weight}) of its shapes applied
    (what :func:`posed_template` gives that level, without posing the others)."""
    return np.asarray(level.neutral, dtype=np.float64) + weighted_shapes(level, weights)


def weighted_shapes(level, weights: dict) -> FloatArray:
    """(n, 3) float: the weighted sum of a level's shapes ({shape: weight})."""
    names = list(level.shape_names)
    out = np.zeros(np.shape(level.neutral))
    for shape, weight in weights.items():
        out += weight * np.asarray(level.deviations[names.index(shape)], dtype=np.float64)
    return out


def _head_deviation(template, coarse_deviation) -> FloatArray:
    """(n_head, 3) float: the head displacement whose carry to the coarse level
    (``template.head_to_coarse``) is ``coarse_deviation``, smooth (uniform Laplacian) and fading
    beyond the face, by damped least squares."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import factorized

    from faceapp.core.nonrigid import uniform_laplacian

    carry = sp.csr_matrix(template.head_to_coarse)
    count = carry.shape[1]
    laplacian = uniform_laplacian(np.asarray(template.head.triangles), count)
    solve = factorized((carry.T @ carry + laplacian.T @ laplacian + 1e-3 * sp.identity(count)).tocsc())
    rhs = carry.T @ np.asarray(coarse_deviation, dtype=np.float64)
    return np.column_stack([solve(rhs[:, axis]) for axis in range(3)])
