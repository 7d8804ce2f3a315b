"""Global alignment of the template to a target: similarity (Umeyama), scaled ICP, global affine.

SPEC section 1, rigid stage: a similarity transform (rotation, translation, uniform scale,
never a reflection) from the landmark pairs in closed form, refined by scaled ICP (alternate
closest points on the target surface and a similarity fit, landmarks kept in every fit), then
one global affine fit on landmarks plus surface matches. The template is moved, the target
never is. Everything is landmark-driven, so any units and facing direction work: orientation
and scale come from the landmark pairs, thresholds are fractions of the face size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from faceapp.core.types import FloatArray, as_finite_points


def _weights(weights, count: int, name: str = "weights") -> FloatArray:
    if weights is None:
        return np.ones(count)
    w = np.ascontiguousarray(weights, dtype=np.float64).ravel()
    if w.shape != (count,):
        raise ValueError(f"{name} must have shape ({count},), got {w.shape}")
    if not np.isfinite(w).all() or (w < 0).any():
        raise ValueError(f"{name} must be finite and non-negative")
    if w.sum() <= 0:
        raise ValueError(f"{name} must not all be zero")
    return w


def _pairs(source, target, weights):
    s = as_finite_points(source, "source")
    t = as_finite_points(target, "target")
    if s.shape != t.shape:
        raise ValueError(f"source and target must have the same shape, got {s.shape} and {t.shape}")
    return s, t, _weights(weights, len(s))


def _freeze_fields(instance, **shapes) -> None:
    """Store each named field of a frozen dataclass as a read-only float64 array of its shape."""
    for name, shape in shapes.items():
        value = np.array(getattr(instance, name), dtype=np.float64).reshape(shape)
        value.flags.writeable = False
        object.__setattr__(instance, name, value)


def _homogeneous(linear, translation) -> FloatArray:
    """(4, 4) float: the homogeneous matrix of ``x -> linear @ x + translation``."""
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = translation
    return m


@dataclass(frozen=True, eq=False)
class Similarity:
    """``x -> scale * rotation @ x + translation`` (a proper rotation: det = +1).

    scale       : float > 0
    rotation    : (3, 3) float
    translation : (3,) float
    """

    scale: float = 1.0
    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        object.__setattr__(self, "scale", float(self.scale))
        _freeze_fields(self, rotation=(3, 3), translation=(3,))

    @classmethod
    def from_matrix(cls, matrix) -> "Similarity":
        """The similarity of a (4, 4) homogeneous matrix (its linear part must be s * rotation)."""
        m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
        linear = m[:3, :3]
        scale = float(np.cbrt(np.linalg.det(linear)))
        if scale <= 0:
            raise ValueError("matrix is a reflection or singular, not a similarity")
        return cls(scale, linear / scale, m[:3, 3])

    def apply(self, points) -> FloatArray:
        """(m, 3) float: the transformed ``points`` (m, 3)."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def apply_vectors(self, vectors) -> FloatArray:
        """(m, 3) float: ``vectors`` rotated (no scale, no translation), e.g. unit normals."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def inverse(self) -> "Similarity":
        rt = self.rotation.T
        return Similarity(1.0 / self.scale, rt, -(rt @ self.translation) / self.scale)

    def compose(self, first: "Similarity") -> "Similarity":
        """The similarity applying ``first`` and then ``self``."""
        return Similarity(self.scale * first.scale, self.rotation @ first.rotation,
                          self.scale * self.rotation @ first.translation + self.translation)

    @property
    def linear(self) -> FloatArray:
        """(3, 3) float: ``scale * rotation``."""
        return self.scale * self.rotation

    @property
    def matrix(self) -> FloatArray:
        """(4, 4) float homogeneous matrix."""
        return _homogeneous(self.linear, self.translation)


@dataclass(frozen=True, eq=False)
class Affine:
    """``x -> linear @ x + translation``.

    linear      : (3, 3) float (det > 0 for every affine this module fits)
    translation : (3,) float
    """

    linear: FloatArray = field(default_factory=lambda: np.eye(3))
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        _freeze_fields(self, linear=(3, 3), translation=(3,))

    @classmethod
    def from_similarity(cls, similarity: Similarity) -> "Affine":
        return cls(similarity.linear, similarity.translation)

    def apply(self, points) -> FloatArray:
        """(m, 3) float: the transformed ``points`` (m, 3)."""
        return np.asarray(points, dtype=np.float64) @ self.linear.T + self.translation

    def apply_normals(self, normals) -> FloatArray:
        """(m, 3) float: unit normals transformed by the inverse transpose of ``linear``."""
        n = np.asarray(normals, dtype=np.float64) @ np.linalg.inv(self.linear)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(length > 0, length, 1.0)

    def inverse(self) -> "Affine":
        inv = np.linalg.inv(self.linear)
        return Affine(inv, -inv @ self.translation)

    def compose(self, first: "Affine | Similarity") -> "Affine":
        """The affine map applying ``first`` and then ``self``."""
        return Affine(self.linear @ first.linear, self.linear @ first.translation + self.translation)

    @property
    def singular_values(self) -> FloatArray:
        """(3,) float: the stretches of ``linear``, largest first."""
        return np.linalg.svd(self.linear, compute_uv=False)

    @property
    def matrix(self) -> FloatArray:
        """(4, 4) float homogeneous matrix."""
        return _homogeneous(self.linear, self.translation)


#: anisotropy of the affine fit relative to the similarity (largest / smallest stretch) up to
#: which the rest shape is the similarity placement, and from which it is the affine one (see
#: :func:`adaptive_rest_fraction`)
ISOTROPIC_STRETCH = 1.10
ANISOTROPIC_STRETCH = 1.20


def stretch_ratio(similarity: Similarity, linear) -> float:
    """Largest / smallest stretch of the (3, 3) map ``linear`` relative to ``similarity`` (1: a
    similarity)."""
    stretches = np.linalg.svd(np.linalg.solve(similarity.linear, np.asarray(linear, dtype=np.float64)),
                              compute_uv=False)
    return float(stretches.max() / stretches.min())


def adaptive_rest_fraction(similarity: Similarity, affine: "Affine") -> float:
    """How far toward the affine fit the registration's rest shape is placed, in [0, 1].

    A face whose affine fit stretches the template about evenly (the ratio of its largest to
    smallest stretch at most :data:`ISOTROPIC_STRETCH`) is a face of the template's proportions:
    the affine's small anisotropy then mostly fits the rim's identity differences, which the
    non-rigid stage follows better from the similarity. A face stretched unevenly (ratio at least
    :data:`ANISOTROPIC_STRETCH`: a stylised character, a long or wide face) needs the affine's
    stretch in its rest. In between: a smoothstep blend (:func:`blended_placement`).
    """
    ratio = stretch_ratio(similarity, affine.linear)
    t = np.clip((ratio - ISOTROPIC_STRETCH) / (ANISOTROPIC_STRETCH - ISOTROPIC_STRETCH), 0.0, 1.0)
    return float(t * t * (3.0 - 2.0 * t))


def blended_placement(similarity: Similarity, affine: "Affine", fraction: float, centre) -> "Affine":
    """The placement ``fraction`` of the way from ``similarity`` to ``affine`` (0: the similarity,
    1: the affine): linear part ``S (S^-1 A)^fraction`` (a matrix power, so stretches blend
    geometrically), and ``centre`` (3,) maps to the same blend of its two images."""
    from scipy.linalg import fractional_matrix_power

    fraction = float(fraction)
    if fraction >= 1.0:
        return affine
    if fraction <= 0.0:
        return Affine.from_similarity(similarity)
    relative = np.linalg.solve(similarity.linear, affine.linear)
    linear = similarity.linear @ np.real(fractional_matrix_power(relative, fraction))
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    image = (1.0 - fraction) * similarity.apply(c[None])[0] + fraction * affine.apply(c[None])[0]
    return Affine(linear, image - linear @ c)


def similarity_from_points(source, target, weights=None) -> Similarity:
    """The similarity ``T`` minimising ``sum_i w_i |T(source_i) - target_i|^2`` (Umeyama 1991).

    Closed form with uniform scale; the rotation is always proper (a mirrored input gives the
    best rotation, never a reflection).

    source  : (k, 3) float, k >= 3 and not all on one line
    target  : (k, 3) float
    weights : (k,) float >= 0, or None for all ones
    """
    s, t, w = _pairs(source, target, weights)
    if len(s) < 3:
        raise ValueError(f"a similarity needs at least 3 point pairs, got {len(s)}")
    w = w / w.sum()
    mu_s = w @ s
    mu_t = w @ t
    sc = s - mu_s
    tc = t - mu_t
    var_s = float(w @ np.einsum("ij,ij->i", sc, sc))
    spread = np.linalg.svd(sc * np.sqrt(w)[:, None], compute_uv=False)
    if var_s <= 0 or spread[1] <= 1e-9 * spread[0]:
        raise ValueError("source points are coincident or collinear: the rotation is undefined")
    covariance = (tc * w[:, None]).T @ sc
    u, d, vt = np.linalg.svd(covariance)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    scale = float((d * sign).sum() / var_s)
    if scale <= 0:
        # only reachable for wildly inconsistent pairs; keep a valid similarity anyway
        scale = float(np.sqrt(w @ np.einsum("ij,ij->i", tc, tc) / var_s))
    translation = mu_t - scale * rotation @ mu_s
    return Similarity(scale, rotation, translation)


def _clamped_stretches(linear, prior_affine: "Affine", max_stretch: float) -> FloatArray:
    """(3, 3) float: ``linear`` with its singular values clamped to [1/max_stretch, max_stretch]
    times the prior's scale (the cube root of its determinant)."""
    u, sigma, vt = np.linalg.svd(linear)
    prior_scale = float(np.cbrt(np.linalg.det(prior_affine.linear)))
    sigma = np.clip(sigma, prior_scale / max_stretch, prior_scale * max_stretch)
    return (u * sigma) @ vt


def affine_from_points(source, target, weights=None, prior: Similarity | Affine | None = None,
                       regularization: float = 0.0, max_stretch: float = 2.0) -> Affine:
    """The affine map minimising ``sum_i w_i |A source_i + b - target_i|^2 + R(A)``.

    ``R(A) = regularization * W * var * |A - A_0|_F^2`` pulls the linear part toward the prior's
    (``W`` total weight, ``var`` the weighted source variance per axis, so ``regularization`` is
    unitless); the result's stretches are kept within ``[1/max_stretch, max_stretch]`` times the
    prior's scale, and a fit that would reflect or collapse returns the prior. Without a prior
    the regulariser pulls toward the best similarity of the same pairs.

    source  : (k, 3) float, k >= 4 points spanning 3-D unless regularised
    target  : (k, 3) float
    weights : (k,) float >= 0, or None
    """
    s, t, w = _pairs(source, target, weights)
    if prior is None:
        prior = similarity_from_points(s, t, w)
    prior_affine = prior if isinstance(prior, Affine) else Affine.from_similarity(prior)
    w = w / w.sum()
    mu_s = w @ s
    mu_t = w @ t
    sc = s - mu_s
    tc = t - mu_t
    ss = (sc * w[:, None]).T @ sc                      # (3, 3) sum w s s^T
    ts = (tc * w[:, None]).T @ sc                      # (3, 3) sum w t s^T
    lam = regularization * np.trace(ss) / 3.0
    system = ss + lam * np.eye(3)
    if np.linalg.cond(system) > 1e12:
        return prior_affine
    linear = np.linalg.solve(system.T, (ts + lam * prior_affine.linear).T).T
    if np.linalg.det(linear) <= 0:
        return prior_affine
    linear = _clamped_stretches(linear, prior_affine, max_stretch)
    return Affine(linear, mu_t - linear @ mu_s)


def affine_point_to_plane(source, target, normals, weights=None, landmark_source=None, landmark_target=None,
                          landmark_weights=None, prior: Similarity | Affine | None = None,
                          regularization: float = 0.05, max_stretch: float = 2.0) -> Affine:
    """The affine map minimising point-to-plane distances plus landmark distances.

    ``sum_i w_i (n_i . (A s_i + b - t_i))^2 + sum_k v_k |A l_k + b - m_k|^2 + R(A)`` with
    ``R(A) = regularization * W * var * |A - A_0|_F^2`` toward the prior's linear part (``W`` the
    total weight, ``var`` the weighted source variance per axis: unitless), stretches kept
    within ``[1/max_stretch, max_stretch]`` of the prior's scale; a fit that would reflect or
    collapse returns the prior. Point-to-plane pairs let the surface slide, so the fit follows
    the target's shape rather than the closest-point bias of point-to-point pairs.

    source, target : (m, 3) float  template points and their matches on the target
    normals        : (m, 3) float  unit target normals at the matches
    landmark_source, landmark_target : (k, 3) float  pairs fitted point-to-point, or None
    prior          : the transform regularised toward (required when there are no landmarks)
    """
    s, t, w = _pairs(source, target, weights)
    nrm = as_finite_points(normals, "normals")
    if nrm.shape != s.shape:
        raise ValueError("normals must have one row per source point")
    if landmark_source is not None:
        ls, lt, lw = _pairs(landmark_source, landmark_target, landmark_weights)
    else:
        ls, lt, lw = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    if prior is None:
        if len(ls) < 3:
            raise ValueError("affine_point_to_plane needs a prior or at least 3 landmark pairs")
        prior = similarity_from_points(ls, lt, lw)
    prior_affine = prior if isinstance(prior, Affine) else Affine.from_similarity(prior)
    total = w.sum() + lw.sum()
    centre = (w @ s + lw @ ls) / total
    sc, lsc = s - centre, ls - centre
    spread = float(np.sqrt((w @ np.einsum("ij,ij->i", sc, sc) + lw @ np.einsum("ij,ij->i", lsc, lsc)) / total))
    if spread <= 0:
        return prior_affine
    sc, lsc = sc / spread, lsc / spread        # unknowns: A' = A * spread, b' = A centre + b
    # rows: point-to-plane  [outer(n, s).ravel(), n] . theta = n . t
    rows = [np.concatenate([np.einsum("ia,ib->iab", nrm, sc).reshape(-1, 9), nrm], axis=1)]
    values = [np.einsum("ij,ij->i", nrm, t)]
    row_w = [w]
    for a in range(3):                          # landmark rows, one per coordinate
        block = np.zeros((len(lsc), 12))
        block[:, 3 * a:3 * a + 3] = lsc
        block[:, 9 + a] = 1.0
        rows.append(block)
        values.append(lt[:, a])
        row_w.append(lw)
    jac = np.concatenate(rows)
    rhs = np.concatenate(values)
    rw = np.concatenate(row_w) / total
    normal = (jac * rw[:, None]).T @ jac
    b = (jac * rw[:, None]).T @ rhs
    lam = regularization / 3.0                  # spread-normalised: var per axis = 1/3
    prior_linear = prior_affine.linear * spread
    normal[:9, :9] += lam * np.eye(9)
    b[:9] += lam * prior_linear.ravel()
    if np.linalg.cond(normal) > 1e12:
        return prior_affine
    theta = np.linalg.solve(normal, b)
    linear = theta[:9].reshape(3, 3) / spread
    if np.linalg.det(linear) <= 0:
        return prior_affine
    linear = _clamped_stretches(linear, prior_affine, max_stretch)
    # b' = A centre + b  ->  b = theta[9:] - A centre (with the clipped A; translation refitted
    # so that the weighted landmark/plane centroid stays where the solve put it)
    translation = theta[9:] - linear @ centre
    return Affine(linear, translation)


def _surface_pairs(points, normals, index, transform, max_distance, max_angle_degrees):
    """Matches of the transformed template points on the target kept by the filters."""
    from faceapp.core.correspondence import compatible_matches

    moved = transform.apply(points)
    moved_normals = (transform.apply_normals(normals) if isinstance(transform, Affine)
                     else transform.apply_vectors(normals))
    matches = index.closest(moved, search_radius=2.0 * max_distance)
    keep = compatible_matches(matches, moved, moved_normals, max_distance, max_angle_degrees)
    return np.flatnonzero(keep), matches


def _icp(fit, points, normals, index, initial, landmark_source, landmark_target, max_distance,
         iterations, max_angle_degrees, landmark_share, tolerance, landmark_weights=None):
    """Alternate closest points and ``fit(points, matches, kept, landmark weights, current)``.

    landmark_weights : (k,) float relative weight of each landmark (1: full; None: all 1). They
                       share the landmarks' total weight out (``landmark_share`` times the surface
                       pairs'), which they do not scale: proposed landmarks, weighed by their
                       confidence, otherwise left the global fits to the surface and the
                       similarity, and a stretched face's affine too weak (ADR 0003 round 8)
    """
    lm_s = as_finite_points(landmark_source, "template landmarks")
    lm_t = as_finite_points(landmark_target, "target landmarks")
    if lm_s.shape != lm_t.shape:
        raise ValueError("template and target landmarks differ in shape")
    relative = _weights(landmark_weights, len(lm_s), "landmark weights")
    relative = relative / relative.mean()
    transform = initial
    used = 0
    for used in range(1, iterations + 1):
        kept, matches = _surface_pairs(points, normals, index, transform, max_distance, max_angle_degrees)
        if len(kept) < 3:
            break
        landmark_weight = landmark_share * len(kept) / max(len(lm_s), 1) * relative
        updated = fit(points[kept], matches, kept, lm_s, lm_t, landmark_weight, transform)
        change = np.abs(updated.apply(points) - transform.apply(points)).max()
        transform = updated
        if change < tolerance:
            break
    return transform, used


def scaled_icp(points, normals, index, initial: Similarity, landmark_source, landmark_target,
               max_distance: float, iterations: int = 10, max_angle_degrees: float = 60.0,
               landmark_share: float = 1.0, tolerance: float = 0.0,
               landmark_weights=None) -> tuple[Similarity, int]:
    """Scaled ICP: refine a similarity by alternating closest points and Umeyama fits.

    Every fit uses the template ``points`` whose closest target point passes the filters
    (distance, normal angle, not on the target's boundary) plus the landmark pairs, which
    carry ``landmark_share`` times the total weight of the surface pairs (so a surface that
    extends beyond the face cannot drag the fit away from the landmarks).

    points          : (n, 3) float  template vertices (template coordinates)
    normals         : (n, 3) float  their unit normals
    index           : faceapp.core.correspondence.SurfaceIndex of the target
    landmark_source : (k, 3) float  template landmarks; landmark_target (k, 3) the target's
    max_distance    : longest accepted match, target units
    tolerance       : stop when no point moves more than this (target units)
    landmark_weights: (k,) float  relative weight of each landmark (e.g. from its confidence), or None
    returns         : (the similarity, iterations used)
    """
    def fit(source, matches, kept, lm_s, lm_t, landmark_weight, _):
        weights = np.concatenate([np.ones(len(source)), landmark_weight])
        return similarity_from_points(np.concatenate([source, lm_s]),
                                      np.concatenate([matches.points[kept], lm_t]), weights)

    return _icp(fit, points, normals, index, initial, landmark_source, landmark_target, max_distance,
                iterations, max_angle_degrees, landmark_share, tolerance, landmark_weights)


def affine_icp(points, normals, index, initial: Similarity, landmark_source, landmark_target,
               max_distance: float, iterations: int = 10, max_angle_degrees: float = 60.0,
               landmark_share: float = 1.0, regularization: float = 0.05, max_stretch: float = 2.0,
               tolerance: float = 0.0, landmark_weights=None) -> tuple[Affine, int]:
    """The global affine stage: ICP with point-to-plane :func:`affine_point_to_plane` fits.

    Each fit is regularised toward ``initial`` (the scaled-ICP similarity), with stretches
    limited to ``[1/max_stretch, max_stretch]`` times its scale, so it cannot collapse or reflect.
    """
    def fit(source, matches, kept, lm_s, lm_t, landmark_weight, _):
        return affine_point_to_plane(source, matches.points[kept], matches.face_normals[kept], None, lm_s, lm_t,
                                     landmark_weight, prior=initial,
                                     regularization=regularization, max_stretch=max_stretch)

    return _icp(fit, points, normals, index, Affine.from_similarity(initial), landmark_source,
                landmark_target, max_distance, iterations, max_angle_degrees, landmark_share, tolerance,
                landmark_weights)
