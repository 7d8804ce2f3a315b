"""Non-rigid registration of the template to a target: rigid start, then coarse-to-fine fitting.

SPEC section 1. The template (coarse ~1,200 vertices, then dense ~4,700) is deformed toward
the target; the coarse stage's stiff steps fit the template's head level (the face + head and
neck, ~1,500 vertices: the ears, jaw line and skull then place the face mask's rim, ADR 0003
round 4) and the face coarse level is read off it for the detailed steps. Each level minimises,
for the vertex positions ``x`` (n, 3),

    E = a * E_c + b * E_s + c * E_m

- ``E_c`` resemble-point (data) term: ``sum_i w_i |x_i - p_i|^2`` where ``p_i`` is the vertex's
  closest target surface point (on a point cloud: its projection onto the tangent plane of the
  nearest point; :func:`_data_targets`), which keeps one matrix for x, y and z; ``w_i`` is 1
  for matches passing the filters (distance, normal compatibility, not on the target's
  boundary, optional curvature agreement), else 0.
- ``E_s`` smoothness, one of
  ``"bending"`` (default): ``|L (x - x_rest)|^2``, ``L`` the uniform graph Laplacian of the
  template and ``x_rest`` the affinely placed template warped onto the landmarks (option
  ``rest_placement``): it resists bending of the displacement
  but not the local scale changes of a real identity change;
  ``"membrane"``: ``|G (x - x_rest)|^2``, ``G`` the edge-difference operator;
  ``"edge_length"`` (the paper's): ``sum_edges (|x_i - x_j| - |x^o_i - x^o_j|)^2``, linearised as
  ``|G x - l^o * u|^2`` with ``u`` the current unit edge directions (``x^o`` = ``x_rest``).
- ``E_m`` landmark term: ``sum_k |B_k x - t_k|^2``, each landmark barycentric in a template
  triangle.

Each iteration solves the normal equations ``(a W + b S + c B^T B) x = rhs`` (a sparse
LDL^T factor, :class:`faceapp.core.sparse_factor.RefactorableFactor`: a new match set refactors
numerically in the same ordering). The factor is reused while the match set barely changes:
then one correction step ``x += M_f^-1 (rhs - M x)`` (exact at convergence) replaces a new
factorisation. The matrix is unitless, so nothing depends on the target's units; thresholds
are fractions of the face size (the diagonal of the target landmarks' bounding box).

:func:`register_iter` is a generator: it yields a :class:`RegistrationStep` per iteration
(cheap: a fresh copy of the current vertices), can be abandoned between yields (``close()``
or stop iterating) and returns a :class:`RegistrationResult` (``StopIteration.value``);
:func:`register` drains it.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace

import numpy as np

from faceapp.core.correspondence import SurfaceIndex, compatible_matches, match_openings
from faceapp.core.expression_rest import RestExpression, estimate_rest_expression, posed_template
from faceapp.core.geometry import VertexNormals, triangle_edges, vertex_normals
from faceapp.core.rigid import (Affine, Similarity, adaptive_rest_fraction, affine_icp, blended_placement, scaled_icp,
                                similarity_from_points)
from faceapp.core.sparse_factor import DiagonalShift, RefactorableFactor
from faceapp.core.steps import restepped
from faceapp.core.types import BoolArray, FloatArray, IntArray, as_finite_points

COARSE_EXTENTS = ("head", "face")
#: closest-point queries look this many times the match distance limit far (farther matches are
#: rejected anyway; a head template's scalp over a bust's headdress then costs little to query)
SEARCH_RADIUS = 2.0
#: the coarse stage's closest-point queries project onto the triangles of this many nearest surface
#: samples (the index's default is 8 on sparsely sampled meshes): its template's edges are many
#: target triangles long, so a match off by part of one does not matter. Measured
#: (benchmarks/registration.py): correspondence p95 the same in every group (meshes 1.04, clouds
#: 1.17, stretched 1.30), the whole registration 11-13% faster on the 5k and 20k remeshes
COARSE_CANDIDATES = 4
SMOOTHNESS_TERMS = ("bending", "gradient", "membrane", "edge_length", "none")
TRIANGLE_PAIRS = ("edge", "vertex")
STAGES = ("rigid", "affine", "coarse", "dense")
REST_PLACEMENTS = ("affine", "similarity", "warp", "similarity_warp")


@dataclass(frozen=True)
class ScheduleStep:
    """One step of the stiffness schedule.

    stiffness       : weight ``b`` of the smoothness term relative to a matched vertex's data weight
    landmark_weight : weight ``c`` of each landmark
    max_iterations  : closest-point/solve rounds at most (fewer once nothing moves)
    """

    stiffness: float
    landmark_weight: float
    max_iterations: int


def _schedule(*steps) -> tuple[ScheduleStep, ...]:
    return tuple(ScheduleStep(*s) for s in steps)


@dataclass(frozen=True)
class RegistrationOptions:
    """Every parameter of a registration, with the defaults that measured best.

    coarse_schedule / dense_schedule : stiffness schedules, stiff to detailed (SPEC section 1). The
                         coarse one starts much stiffer than SPEC's (1000 and 300 before its 20):
                         those first steps act as a smooth global warp toward landmarks and
                         surface, which measured better at the rim on the ground-truth faces
                         (mean p95 over six cases 3.1% -> 2.5% of face size). Its landmark
                         weight halves from the fourth step on (10, 5, 2.5, 2.5 in place of 20,
                         10, 5, 5; ADR 0003 round 6): better in every ground-truth group, most
                         with noisy landmarks (1.20 / 1.14 -> 1.11 / 1.11)
    smoothness         : "bending" (default), "membrane" or "edge_length" (the paper's term)
    bending_factor     : the bending term's stiffness is this times the schedule's (its rows are
                         second differences, smaller than the first differences of the others)
    data_weight        : weight ``a`` of each matched vertex
    max_distance       : matches farther than this fraction of the face size are dropped
    max_normal_angle   : matches whose normal differs by more (degrees) are dropped
    rigid_max_distance / rigid_max_normal_angle : the same filters during the rigid and affine stages
    convergence        : a schedule step ends when the vertices move less than this fraction of the face
                         size in one iteration ...
    convergence_quantile : ... all but the fastest ``1 - convergence_quantile`` of them (1: every
                         vertex, the rule before ADR 0003 round 6; 0.95 measured better on the ground
                         truth, meshes 1.091 -> 1.067, and ends a fit's steps 25-30% sooner: a few
                         vertices still sliding no longer hold every other one in a stiff step)
    refactor_fraction  : refactorise when more than this fraction of the match weights changed
    rigid_iterations   : scaled-ICP rounds on the surface (after the closed-form landmark fit)
    affine_iterations  : global affine rounds (0 skips the affine stage)
    affine_regularization : pull of the affine fit toward the similarity (unitless; 0.1 measured
                         best between faces of normal proportions, which want little affine
                         freedom, and stretched ones, which need it)
    max_stretch        : the affine map's stretches stay within [1/x, x] of the similarity's scale
    landmark_share     : rigid/affine stages: landmarks carry this times the surface pairs' weight
                         in total, whatever their ``landmark_weights`` (those share it out)
    dense              : fit the dense level after the coarse one (False: coarse only)
    curvature_filter   : also drop matches whose Gaussian curvature disagrees (the paper's
                         "most resembling point"; measured neutral or worse, off by default)
    similarity_membrane: weight (times the step's stiffness) of a membrane term pulling the
                         template's local size and shape toward the *similarity* placement.
                         Measured at 0.03: p95 on faces of normal proportions 1.9-3.4% -> 1.0-2.7%,
                         but on faces stretched 30% 2.4-2.8% -> 4.2-6.0%, so off by default
                         (stylised characters differ in proportions); use it for real people
    opening_rings      : vertices within this many edge rings of the mouth and eye openings get
                         no data term (they follow the smoothness): the template's inner lips and
                         lids have no counterpart on a closed-mouth scan or a sculpted bust.
                         Measured mixed on the shared targets' flipped triangles (1-2 rings: fewer
                         on some, more on others), so 0 by default
    match_openings     : a template opening (mouth, eye) whose place and size match a hole of the
                         target mesh (:func:`faceapp.core.correspondence.match_openings`) has its
                         loop vertices matched onto the hole's edge, where the surface matches
                         see only the boundary filter (game and sculpted heads with open eyes or
                         mouths; scans and clouds have no such holes, and nothing changes)
    fold_repairs       : after a level, while triangles are flipped, drop the matches around them
                         and rerun its last schedule step (at most this many times)
    untangle_folds     : after the last level, remove the triangles still turned over by a local
                         fold-free projection (:func:`faceapp.core.folds.untangle`; moves only the
                         vertices around them). Measured on the shared targets: 2-38 folds -> 0
                         with the mean fit error unchanged to 0.003% of face size, in 0.1-0.2 s
    rest_placement     : the rest shape ``x_rest`` that the smoothness holds the displacement to:
                         "affine" (default: the affinely placed template), "similarity" (the
                         similarly placed one; the affine start is unused), "warp" (the affine
                         placement deformed by :func:`landmark_warp` onto the landmarks, also the
                         start of the fit), "similarity_warp" (the same from the similarity).
                         Measured (benchmarks/registration.py, mean correspondence p95 of the 14
                         ground-truth cases, % of face size; meshes / clouds / stretched):
                         affine 2.73 / 3.04 / 3.72, warp 2.51 / 2.69 / 3.32 (better on 11 of 14;
                         face C 0.1-0.25 worse); on 8 of them "similarity" 2.17 / 0.97 / 3.89 and
                         "similarity_warp" 2.00 / 1.02 / 3.12 vs affine 2.86 / 1.86 / 2.55 (real
                         people better, stretched faces worse: for real people only).
                         "warp" is not the default because it amplifies landmark error: with the
                         landmarks perturbed by 1 / 2 / 3% of face size (RMS, as careful clicking
                         gives) on faces A, C, E, mean p95 affine 2.31 / 2.87 / 3.78 vs warp
                         2.27 / 3.15 / 4.30 (scratch run of ground_truth with LANDMARK_NOISE
                         raised): use it with exact landmarks (e.g. from a scanner's markers)
    rest_affine_fraction : with rest "affine" (or "warp"): how far from the similarity toward the
                         affine placement the rest (and start) is put, 0-1 (matrix power of the
                         stretch); None (default) chooses it by the affine's anisotropy
                         (:func:`faceapp.core.rigid.adaptive_rest_fraction`: the similarity for
                         faces of the template's proportions, the affine for unevenly stretched
                         ones; "warp" keeps 1). Measured on the 14 ground-truth cases (mean p95,
                         meshes / clouds / stretched): affine 2.73 / 3.04 / 3.72 -> adaptive
                         2.16 / 2.21 / 3.80; fixed 0.25 / 0.5 trade stretched faces for others
    coarse_extent      : what the coarse stage fits: "head" (default; the template's head level, the
                         ICT face + head and neck, when the template has one: the face mask's rim
                         then lies inside the fitted surface, held by the ears, jaw line and skull,
                         and the face is read off it) or "face" (the coarse face mask alone).
                         Measured (benchmarks/registration.py, correspondence p95 over 14 cases):
                         see ADR 0003 round 4
    head_steps         : with the head: how many of the coarse schedule's first steps fit it (None:
                         all); the rest fit the face level alone, from the face read off the head.
                         5 (stiffness 1000 down to 5): mean correspondence p95 3 / 4 / 5 / 6 / all
                         steps 1.22 / 1.11 / 1.09 / 1.09 / 1.13% on ground-truth meshes, shared
                         targets' fit as good or better (ADR 0003 round 5)
    head_min_coverage  : the head is fitted only when at least this fraction of its vertices beyond
                         the face find a match at the rest placement (a face-only scan: none; it
                         then fits the face mask alone, see :func:`_head_coverage`)
    head_unsure        : (low, high) coverages at which neither choice is clear (stylised heads: the
                         ogre brucewick 0.26-0.36, the monkey suzanne 0.13-0.22; human heads and
                         busts measure 0.59-0.91, face-only scans 0.00): both are fitted, the head
                         and the face mask alone, and the one closer to the target kept (brucewick
                         with proposed landmarks, coverage 0.26: 0.48% with the mask, 0.26% with the
                         head; suzanne: the mask). None: the threshold alone decides
    expression_rest    : read the target's own expression off its landmarks and fit the template
                         posed like it (:mod:`faceapp.core.expression_rest`; ADR 0003 round 9): a
                         face with parted lips, a smile or half-closed eyes is fitted as well as a
                         neutral one; a neutral face gets no or a trace of an expression
    head_max_distance  : the head's longest accepted match (fraction of the face size; the face
                         levels keep ``max_distance``). Measured 0.05 / 0.08 / 0.12 for every level:
                         ground truth better (scale100_D_zup p95 2.06 / 1.42 / 1.53%, the stretched
                         cloud 4.31 / 2.94 / 2.28%), shared targets' fit worse (suzanne 0.33 / 0.42 /
                         0.54%); for the head alone 0.12: the same ground-truth gain, shared fits
                         within 0.015 of 0.05 (suzanne 0.39, brucewick 0.23, nefertiti 0.21%)
    stretched_affine_regularization : when the adaptive rest goes toward the affine (fraction > 0),
                         the affine is refitted with this weaker pull toward the similarity
                         (None: not refitted). The stronger ``affine_regularization`` keeps the
                         anisotropy of faces of normal proportions small, so that it tells them
                         from stretched ones, but it also holds a stretched face's affine short of
                         its stretch (30% stretches measured 12-16%)
    landmark_warp      : the warp's landmark weight (against the smoothness at stiffness 1 in
                         :func:`landmark_warp`) is this times the last coarse step's landmark
                         weight / stiffness (0: no warp): 20 x 2.5 = 50 with the default schedule,
                         nearly interpolating; a schedule that trusts the landmarks less (the
                         landmark proposal's fit) warps less, one that ignores them not at all.
                         Only landmarks of full weight (``landmark_weights`` >= 1: placed or
                         confirmed, not proposed) take part. Measured 1 / 3 / 10 / 100 -> mean
                         p95 2.60 / 2.56 / 2.53 / 2.51 (meshes), 1000 the same as 100. As a start
                         alone (rest "affine") it changes nothing (the stiff first steps undo it)
    deformation_smoothness : weight (times the step's stiffness) of Sumner-Popovic's smoothness:
                         deformation gradients of adjacent triangles (``deformation_pairs``: sharing
                         an "edge" or a "vertex") kept alike. Measured worse on every ground-truth
                         group with bending (0.03-10) and instead of it (0.1-30, ``smoothness=
                         "none"``); with the warp and no bending at 0.1: stretched faces 2.22 ->
                         1.80, normal faces 2.57 -> 2.60, clouds 1.76 -> 2.07 and face C 2.1 ->
                         3.3 (8 cases). Round 8 (ADR 0003): 0.1 with ``bending_factor`` 0.5 better
                         on every group of faces A-E (meshes 1.03 -> 0.89), but the same on the
                         12 held-out faces (0.72), their worst much worse: off by default
    deformation_identity : weight of Sumner-Popovic's identity term (every triangle's deformation
                         gradient kept near I: resists local scale change). 0.01-0.1: clouds
                         better (1.86 -> 1.64), stretched faces worse (2.55 -> 3.45): off
    deformation_pairs  : "edge" (default) or "vertex" (more pairs: measured worse and slower)
    boundary_rows      : the bending rows of the rim: "one_sided" (default; the uniform Laplacian's,
                         holding the displacement constant toward the rim) or "curve" (second
                         difference along the rim only). "curve" measured mixed: stretched faces
                         2.22 -> 2.04 and face D 3.7 -> 2.7, but faces A and C and clouds 0.5-1.0
                         worse (with the warp, 8 cases): off
    boundary_rows_openings : also replace the rows of the mouth and eye openings (with "curve";
                         measured like "curve" alone)
    landmark_release   : on the dense level from its second step, landmarks whose triangle is
                         matched at all three corners weigh this much (1: unchanged). 0.2-0.5
                         measured no change (the dense schedule's data dominates there)
    proposed_landmark_weight : landmarks given with a confidence (proposed, not placed or
                         confirmed) weigh this times their confidence squared: even a sure detector
                         landmark is 0.5-2% of face size off, where a placed one is exact. Measured
                         with the proposals of benchmarks/landmarks.py (fit error with the proposal
                         / with the true or hand-placed landmarks): ground truth (14 cases) median
                         1.09 / 1.08 / 1.07 / 1.05 at 1 / 0.5 / 0.25 / 0.1, within 10% 8 / 9 / 10
                         / 10 cases, correspondence 1.56 / 1.53 / 1.51 / 1.50 x the true
                         landmarks'; six shared scans median 0.99 / 1.02 / 0.98 / 0.98 (walt-head
                         1.32 / 1.21 / 1.35 / 1.22, no trend: the rest within +-0.1). At 0.1 the
                         floor holds every landmark (confidence no longer counts), so 0.25
    confidence_floor   : :func:`landmark_confidence_weights`' floor, for landmarks given with a
                         confidence (proposed ones; placed ones weigh 1); not measured here (the
                         ground-truth landmarks carry no confidence)
    """

    coarse_schedule: tuple[ScheduleStep, ...] = _schedule((1000, 60, 10), (300, 60, 10), (100, 40, 10), (20, 10, 10),
                                                          (5, 5, 10), (2, 2.5, 10), (1, 2.5, 15))
    dense_schedule: tuple[ScheduleStep, ...] = _schedule((2, 5, 6), (1, 5, 10))
    smoothness: str = "bending"
    bending_factor: float = 3.0
    data_weight: float = 1.0
    max_distance: float = 0.05
    max_normal_angle: float = 45.0
    rigid_max_distance: float = 0.1
    rigid_max_normal_angle: float = 60.0
    convergence: float = 2e-4
    convergence_quantile: float = 0.95
    refactor_fraction: float = 0.02
    rigid_iterations: int = 10
    affine_iterations: int = 3
    affine_regularization: float = 0.1
    max_stretch: float = 2.0
    landmark_share: float = 1.0
    dense: bool = True
    curvature_filter: bool = False
    fold_repairs: int = 2
    untangle_folds: bool = True
    opening_rings: int = 0
    match_openings: bool = True
    similarity_membrane: float = 0.0
    deformation_smoothness: float = 0.0
    deformation_identity: float = 0.0
    deformation_pairs: str = "edge"
    rest_placement: str = "affine"
    boundary_rows: str = "one_sided"
    landmark_release: float = 1.0
    proposed_landmark_weight: float = 0.25
    confidence_floor: float = 0.1
    boundary_rows_openings: bool = False
    landmark_warp: float = 20.0
    rest_affine_fraction: float | None = None
    stretched_affine_regularization: float | None = 0.03
    coarse_extent: str = "head"
    head_steps: int | None = 5
    head_max_distance: float = 0.12
    head_min_coverage: float = 0.3
    head_unsure: tuple[float, float] | None = (0.1, 0.5)
    expression_rest: bool = True

    def __post_init__(self):
        if self.smoothness not in SMOOTHNESS_TERMS:
            raise ValueError(f"smoothness must be one of {SMOOTHNESS_TERMS}, got {self.smoothness!r}")
        if self.deformation_pairs not in TRIANGLE_PAIRS:
            raise ValueError(f"deformation_pairs must be one of {TRIANGLE_PAIRS}, got {self.deformation_pairs!r}")
        if self.rest_placement not in REST_PLACEMENTS:
            raise ValueError(f"rest_placement must be one of {REST_PLACEMENTS}, got {self.rest_placement!r}")
        if self.deformation_smoothness < 0 or self.deformation_identity < 0:
            raise ValueError("deformation_smoothness and deformation_identity must be non-negative")
        for name in ("coarse_schedule", "dense_schedule"):
            steps = tuple(s if isinstance(s, ScheduleStep) else ScheduleStep(*s) for s in getattr(self, name))
            if name == "coarse_schedule" and not steps:
                raise ValueError("the coarse schedule needs at least one step")
            for s in steps:
                if s.stiffness < 0 or s.landmark_weight < 0 or s.max_iterations < 0:
                    raise ValueError(f"{name}: weights and iteration counts must be non-negative")
            object.__setattr__(self, name, steps)
        if not 0 < self.max_normal_angle <= 180 or not 0 < self.rigid_max_normal_angle <= 180:
            raise ValueError("normal angles must be in (0, 180] degrees")
        if self.max_distance <= 0 or self.rigid_max_distance <= 0 or self.convergence <= 0:
            raise ValueError("max_distance, rigid_max_distance and convergence must be positive")
        if not 0 <= self.confidence_floor <= 1:
            raise ValueError("confidence_floor must be in [0, 1]")
        if not (np.isfinite(self.proposed_landmark_weight) and self.proposed_landmark_weight > 0):
            raise ValueError("proposed_landmark_weight must be positive")
        if self.landmark_warp < 0:
            raise ValueError("landmark_warp must be non-negative")
        if self.rest_affine_fraction is not None and not 0 <= self.rest_affine_fraction <= 1:
            raise ValueError("rest_affine_fraction must be None (adaptive) or in [0, 1]")
        if not 0 <= self.head_min_coverage <= 1:
            raise ValueError("head_min_coverage must be in [0, 1]")
        if self.head_unsure is not None:
            low, high = self.head_unsure
            if not 0 <= low < high <= 1:
                raise ValueError("head_unsure must be None or (low, high) with 0 <= low < high <= 1, "
                                 f"got {self.head_unsure}")
            object.__setattr__(self, "head_unsure", (float(low), float(high)))
        if self.coarse_extent not in COARSE_EXTENTS:
            raise ValueError(f"coarse_extent must be one of {COARSE_EXTENTS}, got {self.coarse_extent!r}")
        if self.stretched_affine_regularization is not None and self.stretched_affine_regularization < 0:
            raise ValueError("stretched_affine_regularization must be None or non-negative")
        if not 0 < self.convergence_quantile <= 1:
            raise ValueError(f"convergence_quantile must be in (0, 1], got {self.convergence_quantile}")
        if not 0 <= self.landmark_release <= 1:
            raise ValueError("landmark_release must be in [0, 1]")
        if self.boundary_rows not in ("one_sided", "curve"):
            raise ValueError(f"boundary_rows must be 'one_sided' or 'curve', got {self.boundary_rows!r}")
        if self.max_stretch < 1:
            raise ValueError("max_stretch must be at least 1")


@dataclass(frozen=True, eq=False)
class RegistrationStep:
    """One observable iteration.

    stage     : "rigid", "affine", "coarse" or "dense"
    iteration : running count within the stage (0 for the closed-form landmark fit)
    vertices  : (n, 3) float  current vertices of ``level`` in target coordinates (a fresh copy)
    residual  : mean distance of the matched vertices to the target, fraction of the face size
    level     : "coarse" or "dense"
    matched   : fraction of the level's vertices with an accepted match
    fit       : (number, count, extent) when an unsure head coverage runs two fits one after the
                other (``head_unsure``): this step's fit, counting from 0, of ``count``, and what
                it fits ("head" or "face"); None for a single fit
    """

    stage: str
    iteration: int
    vertices: FloatArray
    residual: float
    level: str
    matched: float = 0.0
    fit: tuple[int, int, str] | None = None


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """The conformed template.

    dense / coarse      : (n_d, 3), (n_c, 3) float  conformed vertices in target coordinates
                          (``dense`` is the coarse fit carried up when ``options.dense`` is False)
    similarity          : template -> target similarity of the rigid stage
    affine              : template -> target affine map of the affine stage (the rest shape)
    iterations          : {"rigid", "affine", "coarse", "dense"}: iterations per stage
    timings_s           : {"index", "rigid", "affine", "nonrigid_coarse", "nonrigid_dense"} seconds
                          of computation (time spent by the caller between yields excluded)
    landmark_residuals  : (k,) float  distance of each dense template landmark to the target's,
                          fraction of the face size
    face_size           : diagonal of the target landmarks' bounding box
    flipped_normals     : the target's normals were found to point inward and were reversed
    rest_fraction       : how far from the similarity toward the affine the rest shape was placed
                          (:func:`faceapp.core.rigid.adaptive_rest_fraction` unless set)
    head_coverage       : fraction of the head level's vertices beyond the face that found a match
                          at the rest placement (:func:`_head_coverage`; 0 without a head level)
    head_fitted         : the coarse stage's stiff steps fitted the head level
    head_choice         : when the coverage was unsure (``options.head_unsure``), the mean fit error
                          (fraction of the face size) with and without the head: {"head", "face"}
    matched_openings    : the template openings (of ``mouth``, ``eye_L``, ``eye_R``) the dense fit
                          ended matched onto a hole of the target (``options.match_openings``)
    rest_expression     : the target's own expression read off its landmarks
                          (``options.expression_rest``; None when off); when ``applied``, ``dense``
                          and ``coarse`` are the template posed with its weights, fitted
    """

    dense: FloatArray
    coarse: FloatArray
    similarity: Similarity
    affine: Affine
    iterations: dict
    timings_s: dict
    landmark_residuals: FloatArray
    face_size: float
    flipped_normals: bool = False
    residual: float = 0.0
    rest_fraction: float = 1.0
    head_coverage: float = 0.0
    head_fitted: bool = False
    head_choice: dict | None = None
    matched_openings: tuple[str, ...] = ()
    rest_expression: RestExpression | None = None


def landmark_confidence_weights(confidence, floor: float = 0.1, scale: float = 1.0, placed=None) -> FloatArray:
    """(k,) float: the weight of each landmark's term given its confidence (k,) in [0, 1].

    ``weight = scale * clip(confidence, 0, 1) ** 2``, at least ``floor``: a landmark proposed
    with confidence 0.5 pulls a quarter as hard as a sure one, and none is ignored entirely (a
    registration needs all 44 to orient the template). NaN confidences count as 1 (unknown: as a
    placed landmark). ``scale`` is :attr:`RegistrationOptions.proposed_landmark_weight`.
    placed : (k,) bool, optional: landmarks the user placed, moved or confirmed weigh 1
    """
    c = np.asarray(confidence, dtype=np.float64).reshape(-1)
    if not 0 <= floor <= 1:
        raise ValueError(f"floor must be in [0, 1], got {floor}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive, got {scale}")
    c = np.where(np.isfinite(c), np.clip(c, 0.0, 1.0), 1.0)
    weights = np.maximum(scale * c * c, floor)
    return weights if placed is None else np.where(np.asarray(placed, dtype=bool).reshape(-1), 1.0, weights)


# ---------------------------------------------------------------------- operators
def edge_operator(triangles, n_vertices: int):
    """(e, n) sparse: ``(G x)_e = x_i - x_j`` for every unique edge (i, j) of the triangles."""
    import scipy.sparse as sp

    pairs = triangle_edges(triangles)
    e = len(pairs)
    rows = np.repeat(np.arange(e), 2)
    values = np.tile([1.0, -1.0], e)
    return sp.csr_matrix((values, (rows, pairs.ravel())), shape=(e, n_vertices)), pairs


def uniform_laplacian(triangles, n_vertices: int):
    """(n, n) sparse: ``(L x)_i = x_i - mean of x over the 1-ring of i`` (graph Laplacian)."""
    import scipy.sparse as sp

    g, pairs = edge_operator(triangles, n_vertices)
    adjacency = sp.csr_matrix((np.ones(2 * len(pairs)), (pairs.ravel(), pairs[:, ::-1].ravel())),
                              shape=(n_vertices, n_vertices))
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    inv = sp.diags(1.0 / np.where(degree > 0, degree, 1.0))
    return (sp.identity(n_vertices, format="csr") - inv @ adjacency).tocsr()


def boundary_aware_laplacian(laplacian, loops, mode: str = "curve"):
    """The uniform Laplacian with the rows of boundary-loop vertices replaced.

    A boundary vertex's row of :func:`uniform_laplacian` is one-sided (all its neighbours lie
    inward), so ``|L d|^2`` holds a displacement *constant* toward the boundary. ``mode``:
    ``"curve"`` replaces the row by the second difference along the loop,
    ``x_i - (x_prev + x_next) / 2`` (bending along the rim only, a slope across it is free);
    ``"drop"`` removes it (zero row).

    laplacian : (n, n) sparse
    loops     : sequences of vertex indices, each an ordered closed loop
    """
    import scipy.sparse as sp

    if mode not in ("curve", "drop"):
        raise ValueError(f"mode must be 'curve' or 'drop', got {mode!r}")
    n = laplacian.shape[0]
    on_loop = np.zeros(n, bool)
    rows, cols, vals = [], [], []
    for loop in loops:
        loop = np.asarray(loop, dtype=np.int64)
        if len(loop) < 3:
            continue
        on_loop[loop] = True
        if mode == "curve":
            rows += [loop, loop, loop]
            cols += [loop, np.roll(loop, 1), np.roll(loop, -1)]
            vals += [np.ones(len(loop)), -0.5 * np.ones(len(loop)), -0.5 * np.ones(len(loop))]
    keep = sp.diags((~on_loop).astype(np.float64))
    out = keep @ laplacian
    if rows:
        out = out + sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return out.tocsr()


def gradient_jump_operator(vertices, triangles):
    """(3 e, n) sparse: the jump of the piecewise-linear gradient across every interior edge.

    For a scalar per vertex ``f``, row block e gives ``sqrt(a_e) (grad_t f - grad_s f)`` with
    ``t, s`` the two triangles of edge e and ``a_e`` a third of their area sum, divided by the
    mean edge length squared so that the rows are unitless like the uniform Laplacian's. Its
    null space holds every linear function on a flat mesh and the boundary has no rows of its
    own, so a displacement is extrapolated linearly to the rim instead of being held constant
    there (what the uniform Laplacian's one-sided boundary rows do).
    """
    import scipy.sparse as sp

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    t = len(f)
    corners = v[f]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(normal, axis=1)
    unit = normal / np.where(double_area > 0, double_area, 1.0)[:, None]
    rows, cols, vals = [], [], []
    for k in range(3):
        opposite = corners[:, (k + 2) % 3] - corners[:, (k + 1) % 3]
        grad = np.cross(unit, opposite) / np.where(double_area > 0, double_area, np.inf)[:, None]  # (t, 3)
        for c in range(3):
            rows.append(3 * np.arange(t) + c)
            cols.append(f[:, k])
            vals.append(grad[:, c])
    gradient = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(3 * t, len(v)))
    # interior edges and their two triangles
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(t), 3)
    key = np.sort(edges, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner = key[order], owner[order]
    same = (key[1:] == key[:-1]).all(axis=1)
    first, second = owner[:-1][same], owner[1:][same]
    e = len(first)
    weight = np.sqrt((double_area[first] + double_area[second]) / 6.0)
    mean_edge = float(np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean())
    weight = weight * mean_edge / max(float(np.sqrt(double_area.mean() / 2.0)), 1e-300)
    pick_rows = np.concatenate([3 * np.arange(e)[:, None] + np.arange(3)] * 2).ravel()
    pick_cols = np.concatenate([3 * first[:, None] + np.arange(3), 3 * second[:, None] + np.arange(3)]).ravel()
    pick_vals = np.concatenate([np.repeat(weight, 3), -np.repeat(weight, 3)])
    pick = sp.csr_matrix((pick_vals, (pick_rows, pick_cols)), shape=(3 * e, 3 * t))
    return (pick @ gradient).tocsr()


def triangle_pairs(triangles, kind: str = "edge") -> np.ndarray:
    """(p, 2) int: pairs of triangles (i < j) sharing an edge (``"edge"``) or a vertex (``"vertex"``)."""
    import scipy.sparse as sp

    f = np.asarray(triangles, dtype=np.int64)
    t = len(f)
    if kind == "edge":
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        owner = np.tile(np.arange(t), 3)
        order = np.lexsort((edges[:, 1], edges[:, 0]))
        edges, owner = edges[order], owner[order]
        same = (edges[1:] == edges[:-1]).all(axis=1)
        pairs = np.sort(np.stack([owner[:-1][same], owner[1:][same]], axis=1), axis=1)
    elif kind == "vertex":
        n = int(f.max()) + 1 if t else 0
        incidence = sp.csr_matrix((np.ones(3 * t), (np.repeat(np.arange(t), 3), f.ravel())), shape=(t, n))
        shared = sp.triu(incidence @ incidence.T, k=1).tocoo()
        pairs = np.stack([shared.row, shared.col], axis=1).astype(np.int64)
    else:
        raise ValueError(f"kind must be 'edge' or 'vertex', got {kind!r}")
    return np.unique(pairs, axis=0)


def deformation_gradient_operator(rest_vertices, triangles):
    """(3 t, n + t) sparse: Sumner-Popovic deformation gradients of every triangle, linear in ``z``.

    The unknowns are ``z = [x; w]`` ((n + t, 3)): the deformed vertices ``x`` and, per triangle, its
    deformed *fourth vector* ``w_i`` (Sumner and Popovic 2004: the rest triangle is completed to a
    tetrahedron by ``n_i = cross(e1, e2) / sqrt(|cross(e1, e2)|)``, a normal as long as an edge, and
    its deformed counterpart is a free unknown). With ``V_i = [e1, e2, n_i]`` (rest edges) and
    ``V~_i = [x_b - x_a, x_c - x_a, w_i]``, rows ``3 i .. 3 i + 2`` of ``(op @ z)`` are the rows of
    ``T_i^T = (V~_i V_i^-1)^T`` times ``h``, the mean rest edge length, so that ``|op z - op z_rest|^2``
    has the units of a squared length like the data term and nothing depends on the target's units.
    Every affine map ``x = A r + b`` (with ``w_i = A n_i``) gives ``T_i = A`` on every triangle.

    rest_vertices : (n, 3) float  rest shape (``T_i = I`` there, with ``w_i = n_i``)
    triangles     : (t, 3) int
    returns       : (operator, (t, 3) float rest fourth vectors ``n_i``, (t,) float area / mean area)
    """
    import scipy.sparse as sp

    v = np.asarray(rest_vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    n, t = len(v), len(f)
    e1 = v[f[:, 1]] - v[f[:, 0]]
    e2 = v[f[:, 2]] - v[f[:, 0]]
    cross = np.cross(e1, e2)
    double_area = np.linalg.norm(cross, axis=1)
    if t and double_area.min() <= 1e-12 * double_area.mean():
        raise ValueError("deformation gradients need non-degenerate rest triangles")
    fourth = cross / np.sqrt(double_area)[:, None]
    frame = np.stack([e1, e2, fourth], axis=2)                        # (t, 3, 3): columns e1, e2, n
    m = np.transpose(np.linalg.inv(frame), (0, 2, 1))                 # V^-T: row r of T^T = sum_k m[r, k] col_k(V~)
    mean_edge = float(np.mean(np.linalg.norm(np.concatenate([e1, e2, e2 - e1]), axis=1)))
    m = m * mean_edge
    rows = np.repeat(3 * np.arange(t)[:, None] + np.arange(3), 4, axis=1)            # (t*3, 4)
    rows = rows.reshape(t, 3, 4)
    cols = np.stack([f[:, 0], f[:, 1], f[:, 2], n + np.arange(t)], axis=1)             # (t, 4)
    cols = np.broadcast_to(cols[:, None, :], (t, 3, 4))
    vals = np.stack([-(m[:, :, 0] + m[:, :, 1]), m[:, :, 0], m[:, :, 1], m[:, :, 2]], axis=2)   # (t, 3, 4)
    operator = sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * t, n + t))
    return operator, fourth, double_area / double_area.mean()


def pair_difference_operator(pairs, count: int, block: int = 3):
    """(block p, block count) sparse: row block k is block ``pairs[k, 0]`` minus block ``pairs[k, 1]``."""
    import scipy.sparse as sp

    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    p = len(pairs)
    offsets = np.arange(block)
    rows = np.concatenate([(block * np.arange(p)[:, None] + offsets).ravel()] * 2)
    cols = np.concatenate([(block * pairs[:, 0][:, None] + offsets).ravel(),
                           (block * pairs[:, 1][:, None] + offsets).ravel()])
    vals = np.concatenate([np.ones(block * p), -np.ones(block * p)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(block * p, block * count))


def landmark_operator(triangles, landmark_triangles, landmark_barycentric, n_vertices: int):
    """(k, n) sparse: row k gives landmark k as barycentric combination of its triangle's corners."""
    import scipy.sparse as sp

    corners = np.asarray(triangles, dtype=np.int64)[np.asarray(landmark_triangles, dtype=np.int64)]
    k = len(corners)
    return sp.csr_matrix((np.asarray(landmark_barycentric, dtype=np.float64).ravel(),
                          (np.repeat(np.arange(k), 3), corners.ravel())), shape=(k, n_vertices))


def gaussian_curvature(vertices, triangles) -> FloatArray:
    """(n,) float: angle defect over a third of the 1-ring area (0 on boundary vertices' missing part).

    Multiplied by the squared face size it is unitless; used by the optional curvature filter.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    corners = v[f]
    angle_sum = np.zeros(len(v))
    area = np.zeros(len(v))
    tri_area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    for k in range(3):
        a = corners[:, (k + 1) % 3] - corners[:, k]
        b = corners[:, (k + 2) % 3] - corners[:, k]
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        np.add.at(angle_sum, f[:, k], np.arccos(np.clip(cos, -1, 1)))
        np.add.at(area, f[:, k], tri_area / 3)
    return (2 * np.pi - angle_sum) / np.where(area > 0, area, np.inf)


# ---------------------------------------------------------------------- one level
class _LevelFit:
    """The sparse pieces of one template level, built once per registration.

    The unknowns are ``z`` ((size, 3)): the level's vertices, followed (when a deformation-gradient
    term is used) by one fourth vector per triangle (:func:`deformation_gradient_operator`).
    The smoothness is a sum of parts ``weight * |op z - op z_rest|^2`` (``z_rest`` the rest shape).

    landmark_weights : (k,) float  per-landmark weight of the landmark term (1: full)
    """

    def __init__(self, level, rest: FloatArray, options: RegistrationOptions, similar: FloatArray | None = None,
                 landmark_weights=None):
        import scipy.sparse as sp

        self.level = level
        self.triangles = np.asarray(level.triangles, dtype=np.int64)
        self.rest = rest
        n = len(rest)
        self.n = n
        self.vertex_normals = VertexNormals(self.triangles, n)
        self.openings = _opening_loops(level)
        g, pairs = edge_operator(self.triangles, n)
        self.g = g
        self.rest_lengths = np.linalg.norm(g @ rest, axis=1)
        self.dynamic_edge_length = options.smoothness == "edge_length"
        gradients = options.deformation_smoothness > 0 or options.deformation_identity > 0
        fourth = np.zeros((0, 3))
        if gradients:
            gradient_op, fourth, area = deformation_gradient_operator(rest, self.triangles)
        self.size = n + len(fourth)
        self.rest_z = np.vstack([rest, fourth])

        def pad(op):
            if self.size == n:
                return op.tocsr()
            return sp.hstack([op, sp.csr_matrix((op.shape[0], self.size - n))]).tocsr()

        # smoothness parts (operator, weight, static target?)
        self.parts = []
        if options.smoothness == "bending":
            laplacian = uniform_laplacian(self.triangles, n)
            if options.boundary_rows != "one_sided":
                loops = [np.asarray(level.rim, dtype=np.int64)]
                if options.boundary_rows_openings:
                    loops += [np.asarray(v, dtype=np.int64) for v in level.openings.values()]
                laplacian = boundary_aware_laplacian(laplacian, loops, options.boundary_rows)
            self.parts.append((pad(laplacian), options.bending_factor, True))
        elif options.smoothness == "gradient":
            self.parts.append((pad(gradient_jump_operator(level.neutral, self.triangles)), options.bending_factor, True))
        elif options.smoothness == "membrane":
            self.parts.append((pad(g), 1.0, True))
        elif options.smoothness == "edge_length":
            self.parts.append((pad(g), 1.0, False))
        # deformation gradients: rows weighted by the square root of the (mean) area they stand for
        if options.deformation_smoothness > 0:
            tri_pairs = triangle_pairs(self.triangles, options.deformation_pairs)
            pair_area = np.repeat(np.sqrt(0.5 * (area[tri_pairs[:, 0]] + area[tri_pairs[:, 1]])), 3)
            difference = sp.diags(pair_area) @ pair_difference_operator(tri_pairs, len(self.triangles))
            self.parts.append(((difference @ gradient_op).tocsr(), options.deformation_smoothness, True))
        if options.deformation_identity > 0:
            self.parts.append(((sp.diags(np.repeat(np.sqrt(area), 3)) @ gradient_op).tocsr(),
                               options.deformation_identity, True))
        self._assemble_smoothness(None)
        # membrane toward the similarly placed template (local size and shape kept from the rigid stage)
        gram = (g.T @ g).tocsr()
        self.membrane = gram if self.size == n else sp.block_diag(
            [gram, sp.csr_matrix((self.size - n, self.size - n))]).tocsr()
        self.membrane_rest = self.pad_rows((g.T @ g) @ (rest if similar is None else similar))
        self.landmarks = pad(landmark_operator(self.triangles, level.landmark_triangles, level.landmark_barycentric,
                                               n))
        k = self.landmarks.shape[0]
        weights = np.ones(k) if landmark_weights is None else np.asarray(landmark_weights, dtype=np.float64)
        if weights.shape != (k,) or not np.isfinite(weights).all() or (weights < 0).any():
            raise ValueError(f"landmark_weights must be {k} non-negative numbers")
        self.landmark_scale = np.sqrt(weights)
        self.landmarks = (sp.diags(self.landmark_scale) @ self.landmarks).tocsr()
        self.landmarks_gram = (self.landmarks.T @ self.landmarks).tocsr()

    def pad_rows(self, values: FloatArray) -> FloatArray:
        """(size, 3) float: per-vertex rows (n, 3) followed by zeros for the fourth vectors."""
        if self.size == self.n:
            return values
        return np.vstack([values, np.zeros((self.size - self.n, values.shape[1]))])

    def initial_unknowns(self, x: FloatArray) -> FloatArray:
        """(size, 3) float: the vertices ``x`` and the fourth vectors of their triangles."""
        if self.size == self.n:
            return x.copy()
        corners = x[self.triangles]
        cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        length = np.linalg.norm(cross, axis=1, keepdims=True)
        return np.vstack([x, cross / np.sqrt(np.where(length > 0, length, 1.0))])

    def _assemble_smoothness(self, row_weights):
        """smooth = sum_k w_k op_k^T D_k op_k (D_k = diag(row_weights[k]) or I) and its static rhs."""
        import scipy.sparse as sp

        smooth = sp.csr_matrix((self.size, self.size))
        static = sp.csr_matrix((self.size, self.size))
        self.edge_length_weight = 0.0
        for k, (op, weight, is_static) in enumerate(self.parts):
            rows = op if row_weights is None else (sp.diags(row_weights[k]) @ op)
            gram = weight * (op.T @ rows)
            smooth = smooth + gram
            if is_static:
                static = static + gram
        self.smooth = smooth.tocsr()
        self.smooth_rest = static @ self.rest_z
        self.edge_rows = None if row_weights is None or not self.dynamic_edge_length else row_weights[0]

    def smooth_rhs(self, x: FloatArray) -> FloatArray:
        """(size, 3) float: the smoothness term's right-hand side at the current vertices ``x``."""
        if not self.dynamic_edge_length:
            return self.smooth_rest
        direction = self.g @ x
        length = np.linalg.norm(direction, axis=1, keepdims=True)
        direction /= np.where(length > 0, length, 1.0)
        target = self.rest_lengths[:, None] * direction
        if self.edge_rows is not None:
            target = self.edge_rows[:, None] * target
        return self.smooth_rest + self.parts[0][1] * self.pad_rows(self.g.T @ target)

    def stiffened(self, vertices, factor: float) -> "_LevelFit":
        """A copy whose smoothness rows touching ``vertices`` (n,) bool weigh ``factor`` times more."""
        import copy

        import scipy.sparse as sp

        mask = self.pad_rows(vertices.astype(np.float64)[:, None])[:, 0]
        row_weights = [np.where((abs(op) @ mask) > 0, factor, 1.0) for op, _, _ in self.parts]
        other = copy.copy(self)
        other._assemble_smoothness(row_weights)
        # landmarks inside the stiffened region pull less (a landmark dragging a fold open)
        inside = (abs(self.landmarks) @ mask) > 0
        scale = np.where(inside, 1.0 / factor, 1.0)
        other.landmarks = (sp.diags(scale) @ self.landmarks).tocsr()
        other.landmarks_gram = (other.landmarks.T @ other.landmarks).tocsr()
        other.landmark_scale = scale * self.landmark_scale
        return other


def _face_size(landmarks: FloatArray) -> float:
    return float(np.linalg.norm(landmarks.max(axis=0) - landmarks.min(axis=0)))


class _Clock:
    """Accumulates computation time per stage, excluding the caller's time between yields."""

    def __init__(self):
        self.totals: dict[str, float] = {}
        self._stage = None
        self._start = 0.0

    def start(self, stage: str):
        self._stage, self._start = stage, time.perf_counter()

    def pause(self):
        if self._stage is not None:
            self.totals[self._stage] = self.totals.get(self._stage, 0.0) + time.perf_counter() - self._start
            self._stage = None

    def resume(self, stage: str):
        self.start(stage)


def _orient(index: SurfaceIndex, points, normals, max_distance) -> tuple[SurfaceIndex, bool]:
    """The index with its normals reversed when most close matches face against the template's.

    (Not for a point cloud with estimated normals: those are matched as unoriented lines.)
    """
    if getattr(index, "normals_estimated", False):
        return index, False
    matches = index.closest(points)
    near = matches.distances <= max_distance
    if near.sum() < 10:
        return index, False
    cos = np.einsum("ij,ij->i", normals[near], matches.normals[near])
    if np.median(cos) < 0:
        return index.flipped(), True
    return index, False


def landmark_warp(fit: "_LevelFit", target_landmarks: FloatArray, landmark_weight: float,
                  use=None) -> FloatArray:
    """(n, 3) float: the level deformed by its landmarks and smoothness alone (no surface data).

    Minimises ``E_s + landmark_weight * E_m`` (stiffness 1; a term that depends on the current
    shape, like the edge lengths', linearised at the rest shape): the smoothness term extends
    the landmarks' displacement over the template (to the rim, where no landmark is).

    target_landmarks : (k, 3) float
    use              : (k,) bool  the landmarks that take part (None: all)
    """
    import scipy.sparse as sp

    rows = fit.landmarks if use is None else (sp.diags(np.asarray(use, dtype=np.float64)) @ fit.landmarks).tocsr()
    matrix = (fit.smooth + landmark_weight * (rows.T @ rows) + sp.identity(fit.size) * 1e-9).tocsr()
    rhs = (fit.smooth_rhs(fit.rest) + 1e-9 * fit.rest_z
           + landmark_weight * (rows.T @ (fit.landmark_scale[:, None] * target_landmarks)))
    return RefactorableFactor(matrix).solve(rhs)[:fit.n]


def _data_targets(x: FloatArray, matches, is_points: bool) -> tuple[FloatArray, FloatArray]:
    """The data term's target of every vertex and its distance: (n, 3) and (n,) float.

    On a mesh, the closest surface point itself: it moves continuously with ``x``. (The plane of
    the closest triangle, used before, is the same point wherever the closest point is inside a
    triangle, but jumps where it crosses an edge: rounding-level changes of a solve then moved the
    mean fit error of real scans by up to half, suzanne 0.33 vs 0.49% of face size; now the
    results agree to 1e-10. ADR 0003 round 6.)
    On a cloud, the projection onto the nearest point's tangent plane, so the template can slide
    between the samples.
    """
    if not is_points:
        return matches.points, matches.distances
    offset = np.einsum("ij,ij->i", x - matches.points, matches.face_normals)
    return x - offset[:, None] * matches.face_normals, np.abs(offset)


def _opening_loops(level) -> list[IntArray]:
    """The level's opening loops (mouth, eye_L, eye_R) as vertex-index arrays, in its order."""
    return [np.asarray(loop, dtype=np.int64) for loop in level.openings.values()]


def _hole_matches(loops, x: FloatArray, index: SurfaceIndex):
    """:func:`match_openings` of the opening ``loops`` at the vertices ``x``: per loop, None or
    (its points on the matched hole's edge, their distances)."""
    return match_openings([x[loop] for loop in loops], index.boundary_curves)


def _onto_matched_holes(fit: _LevelFit, x: FloatArray, index: SurfaceIndex, projected: FloatArray, offset: FloatArray,
                        keep: BoolArray, no_data, max_distance: float) -> tuple[FloatArray, FloatArray]:
    """The data targets with every opening that matches a target hole matched onto its edge:
    (projected (n, 3), offset (n,)), copies; ``keep`` (n,) bool is set for those vertices in place.
    Vertices in ``no_data`` (n,) bool, or farther than ``max_distance`` from the edge, keep
    their surface match."""
    holes = _hole_matches(fit.openings, x, index)
    projected, offset = projected.copy(), offset.copy()
    for loop, hole in zip(fit.openings, holes):
        if hole is None:
            continue
        points, distances = hole
        use = distances <= max_distance
        if no_data is not None:
            use &= ~no_data[loop]
        projected[loop[use]], offset[loop[use]] = points[use], distances[use]
        keep[loop[use]] = True
    return projected, offset


def _fit_level(fit: _LevelFit, x: FloatArray, index: SurfaceIndex, target_landmarks: FloatArray,
               schedule, stage: str, options: RegistrationOptions, face_size: float, clock: _Clock,
               target_curvature=None, first_iteration: int = 0, no_data=None, release: float = 1.0):
    """Generator over the schedule's iterations of one level; returns (vertices, iterations, residual).

    no_data : (n,) bool  vertices whose matches are ignored (they follow the smoothness term)
    release : from the schedule's second step on, landmarks whose triangle has surface matches at
              all three corners weigh this much (1: unchanged)
    """
    import scipy.sparse as sp

    max_distance = options.max_distance * face_size
    tolerance = options.convergence * face_size
    landmark_rhs = fit.landmarks.T @ (fit.landmark_scale[:, None] * target_landmarks)
    factor = None
    factor_key = None
    factor_weights = None
    iteration = first_iteration
    residual = 0.0
    z = fit.initial_unknowns(x)
    n = fit.n
    landmark_gram = fit.landmarks_gram
    landmark_corners = fit.triangles[np.asarray(fit.level.landmark_triangles, dtype=np.int64)]
    keep = None
    candidates = COARSE_CANDIDATES if stage == "coarse" else None
    for step_index, step in enumerate(schedule):
        b = step.stiffness
        c = step.landmark_weight
        m = step.stiffness * options.similarity_membrane
        if release != 1.0 and step_index > 0 and keep is not None:
            reliable = keep[landmark_corners].all(axis=1)
            scale = np.where(reliable, release, 1.0)
            landmark_gram = (fit.landmarks.T @ sp.diags(scale) @ fit.landmarks).tocsr()
            landmark_rhs = fit.landmarks.T @ ((scale * fit.landmark_scale)[:, None] * target_landmarks)
        base = (b * fit.smooth + c * landmark_gram + m * fit.membrane).tocsr()
        shifted = DiagonalShift(base)
        for _ in range(step.max_iterations):
            normals = fit.vertex_normals(x)
            matches = index.closest(x, search_radius=SEARCH_RADIUS * max_distance, candidates=candidates)
            keep = compatible_matches(matches, x, normals, max_distance, options.max_normal_angle)
            if options.curvature_filter and target_curvature is not None:
                keep &= _curvature_agrees(fit, x, matches, index, target_curvature, face_size)
            if no_data is not None:
                keep &= ~no_data
            projected, offset = _data_targets(x, matches, index.is_points)
            if options.match_openings and fit.openings and index.boundary_curves:
                projected, offset = _onto_matched_holes(fit, x, index, projected, offset, keep, no_data, max_distance)
            w = options.data_weight * keep.astype(np.float64)
            rhs = (fit.pad_rows(w[:, None] * projected) + b * fit.smooth_rhs(x) + c * landmark_rhs
                   + m * fit.membrane_rest)
            diagonal = np.full(fit.size, 1e-9 * (1.0 + b))
            diagonal[:n] += w
            key = (b, c, m, step_index if release != 1.0 else 0)
            changed = (np.count_nonzero(w != factor_weights) / n) if factor_weights is not None else 1.0
            if factor is None or key != factor_key or changed > options.refactor_fraction:
                upper = shifted.upper(diagonal)
                factor = (RefactorableFactor(upper, upper=True) if factor is None
                          else factor.refactor(upper, upper=True))
                factor_key, factor_weights = key, w
                z_new = factor.solve(rhs)
            else:                                   # one refinement step on the factor of a nearby matrix
                z_new = z + factor.solve(rhs - base @ z - diagonal[:, None] * z)
            x_new = z_new[:n]
            move = float(np.quantile(np.linalg.norm(x_new - x, axis=1), options.convergence_quantile))
            x, z = x_new, z_new
            iteration += 1
            residual = float(offset[keep].mean() / face_size) if keep.any() else float("inf")
            clock.pause()
            yield RegistrationStep(stage, iteration, x.copy(), residual, fit.level.name, float(keep.mean()))
            clock.resume(stage)
            if move < tolerance:
                break
    return x, iteration, residual


def _fit_level_without_folds(fit: _LevelFit, x, index, target_landmarks, schedule, stage, options, face_size,
                             clock, target_curvature=None, release: float = 1.0):
    """:func:`_fit_level`, then fold repair: while triangles are flipped (see
    :func:`faceapp.core.metrics.flipped_triangle_mask`), ignore the matches of their vertices and
    two rings around, make the smoothness there 10 times stiffer (100, 1000 on later rounds) and
    the landmarks there as much weaker, and rerun the schedule's last step, at most
    ``options.fold_repairs`` times. (Measured: removes folds driven by matches, e.g. at the eye
    corners of a noisy cloud; not all folds at the tight lip-corner roll of sculpted busts. A round
    that does not reduce the count is discarded: the result is the fit before it.)"""
    from faceapp.core.metrics import flipped_triangle_mask

    adjacency = (abs(fit.g.T) @ abs(fit.g)).tocsr()                  # vertex-vertex (and self) adjacency
    no_data = np.zeros(fit.n, bool)
    if options.opening_rings > 0:
        near = np.zeros(fit.n)
        for loop in getattr(fit.level, "openings", {}).values():
            near[np.asarray(loop, dtype=np.int64)] = 1.0
        for _ in range(options.opening_rings):
            near = adjacency @ near
        no_data |= near > 0
    x, iterations, residual = yield from _fit_level(fit, x, index, target_landmarks, schedule, stage, options,
                                                    face_size, clock, target_curvature,
                                                    no_data=no_data if no_data.any() else None, release=release)
    flipped = flipped_triangle_mask(fit.rest, x, fit.triangles)
    for repair_round in range(1, options.fold_repairs + 1):
        if not flipped.any() or not schedule:
            break
        bad = np.zeros(fit.n)
        bad[np.unique(fit.triangles[flipped])] = 1.0
        no_data |= (adjacency @ (adjacency @ bad)) > 0                # the triangles' vertices and 2 rings
        x_new, iterations, residual_new = yield from _fit_level(
            fit.stiffened(no_data, 10.0 ** repair_round), x, index, target_landmarks, schedule[-1:], stage, options,
            face_size, clock, target_curvature, first_iteration=iterations, no_data=no_data)
        flipped_new = flipped_triangle_mask(fit.rest, x_new, fit.triangles)
        if flipped_new.sum() >= flipped.sum():
            break                                                   # no better: keep the fit before this round
        x, residual, flipped = x_new, residual_new, flipped_new
    return x, iterations, residual


def _curvature_agrees(fit, x, matches, index, target_curvature, face_size, ratio: float = 4.0):
    """Matches whose Gaussian curvature (unitless: times face size^2) agrees within ``ratio``.

    Flat regions (|K| below 1 / (0.05 face size)^2 on both sides) always agree.
    """
    k_template = gaussian_curvature(x, fit.triangles) * face_size ** 2
    if index.is_points:
        k_target = target_curvature[index.nearest_point(matches.points)]
    else:
        corners = index.triangles[matches.triangles]
        k_target = np.einsum("mk,mk->m", matches.barycentric, target_curvature[corners])
    flat = 400.0
    both_flat = (np.abs(k_template) < flat) & (np.abs(k_target) < flat)
    same_sign = np.sign(k_template) == np.sign(k_target)
    close = np.abs(k_template) <= ratio * np.abs(k_target) + flat
    close &= np.abs(k_target) <= ratio * np.abs(k_template) + flat
    return both_flat | (same_sign & close)


# ---------------------------------------------------------------------- the whole registration
#: head level vertices farther than this (fraction of the face size) from the face mask are
#: "beyond the face": the ears, skull and neck whose matches tell whether the target has a head
HEAD_BEYOND_FACE = 0.05


@functools.lru_cache(maxsize=4)
def _head_beyond_face(template) -> np.ndarray:
    """(n_head,) bool: the head level's vertices beyond the face (:data:`HEAD_BEYOND_FACE`), once
    per template."""
    from scipy.spatial import cKDTree

    lm = template.coarse.landmark_positions()
    size = float(np.linalg.norm(lm.max(axis=0) - lm.min(axis=0)))
    return cKDTree(np.asarray(template.coarse.neutral)).query(np.asarray(template.head.neutral))[0] > \
        HEAD_BEYOND_FACE * size


def _head_coverage(template, placement, index: SurfaceIndex, options, face_size: float) -> float:
    """Fraction of the head level's vertices beyond the face (:data:`HEAD_BEYOND_FACE`) with a
    compatible match at ``placement``. Measured: 0.59-0.91 on heads and busts, 0.36 on the ogre
    brucewick, 0.13 on the monkey suzanne, 0.00 on face-only scans and masks (where fitting the
    head measured worse than the mask alone: remesh20k_B cut to the face p95 2.27 -> 3.11%)."""
    beyond = _head_beyond_face(template)
    placed_head = placement.apply(np.asarray(template.head.neutral))
    placed = placed_head[beyond]
    normals = vertex_normals(placed_head, np.asarray(template.head.triangles))[beyond]
    distance = options.head_max_distance * face_size
    matches = index.closest(placed, search_radius=SEARCH_RADIUS * distance)
    return float(compatible_matches(matches, placed, normals, distance, options.max_normal_angle).mean())


def _carry(matrix, rest: FloatArray, fitted: FloatArray, fitted_rest: FloatArray) -> FloatArray:
    """(m, 3) float: ``rest`` (m, 3) moved by a fitted level's displacement carried by ``matrix``
    ((m, n) sparse: the upsampling stencil, or the head -> face embedding)."""
    return rest + matrix @ (fitted - fitted_rest)


def _carried(steps, matrix, rest, fitted_rest, level_name: str):
    """Re-yield a level fit's steps with its vertices carried to another level (:func:`_carry`),
    so that observers see the face template while the head is fitted; returns the fit's result."""
    return restepped(steps, lambda step: replace(step, vertices=_carry(matrix, rest, step.vertices, fitted_rest),
                                                  level=level_name))


def register_iter(index: SurfaceIndex, target_landmarks, template, options: RegistrationOptions | None = None, *,
                  landmark_weights=None):
    """Fit the template to a target, yielding a :class:`RegistrationStep` per iteration.

    index            : SurfaceIndex of the target (built once; :meth:`SurfaceIndex.from_mesh`)
    target_landmarks : (k, 3) float  the target's landmarks in ``template.landmark_names`` order
    template         : faceapp.io.template.Template (coarse and dense levels, upsample matrix)
    landmark_weights : (k,) float >= 0  relative weight of each landmark in every stage (None: all 1;
                       :func:`landmark_confidence_weights` maps a LandmarkSet's confidence to these)
    returns          : RegistrationResult (as ``StopIteration.value``; :func:`register` returns it)

    Stages: "rigid" (closed-form similarity on the landmarks, then scaled ICP on the surface),
    "affine" (global affine fit), "coarse" (coarse level through its schedule), "dense" (the
    coarse displacement carried to the dense level with ``template.upsample``, then its schedule).
    """
    options = options or RegistrationOptions()
    clock = _Clock()
    clock.start("rigid")
    landmarks = as_finite_points(target_landmarks, "target landmarks")
    coarse, dense = template.coarse, template.dense
    if len(landmarks) != len(coarse.landmark_triangles):
        raise ValueError(f"expected {len(coarse.landmark_triangles)} target landmarks, got {len(landmarks)}")
    face_size = _face_size(landmarks)
    if face_size <= 0:
        raise ValueError("the target landmarks are all at one point")
    if landmark_weights is not None:
        landmark_weights = np.asarray(landmark_weights, dtype=np.float64).reshape(-1)
        if (landmark_weights.shape != (len(landmarks),) or not np.isfinite(landmark_weights).all()
                or (landmark_weights < 0).any() or landmark_weights.sum() <= 0):
            raise ValueError(f"landmark_weights must be {len(landmarks)} non-negative numbers, not all zero")
    rest_expression = None
    if options.expression_rest:
        # a face scanned or modelled with an expression: the template posed like it is the rest
        rest_expression = estimate_rest_expression(coarse, landmarks, landmark_weights)
        if rest_expression.applied:
            template = posed_template(template, rest_expression.weights)
            coarse, dense = template.coarse, template.dense
        options = replace(options, expression_rest=False)
    coarse_neutral = np.asarray(coarse.neutral, dtype=np.float64)
    coarse_triangles = np.asarray(coarse.triangles, dtype=np.int64)
    coarse_normals = vertex_normals(coarse_neutral, coarse_triangles)
    template_landmarks = coarse.landmark_positions()

    # rigid: closed form on the landmarks, orientation check, scaled ICP on the surface
    similarity = similarity_from_points(template_landmarks, landmarks, landmark_weights)
    rigid_distance = options.rigid_max_distance * face_size
    index, flipped = _orient(index, similarity.apply(coarse_neutral), similarity.apply_vectors(coarse_normals),
                             rigid_distance)
    clock.pause()
    yield RegistrationStep("rigid", 0, similarity.apply(coarse_neutral), float("nan"), "coarse")
    clock.resume("rigid")
    iterations = {"rigid": 0, "affine": 0, "coarse": 0, "dense": 0}
    if options.rigid_iterations > 0:
        similarity, used = scaled_icp(coarse_neutral, coarse_normals, index, similarity, template_landmarks,
                                      landmarks, rigid_distance, options.rigid_iterations,
                                      options.rigid_max_normal_angle, options.landmark_share,
                                      tolerance=options.convergence * face_size, landmark_weights=landmark_weights)
        iterations["rigid"] = used
        clock.pause()
        yield RegistrationStep("rigid", used, similarity.apply(coarse_neutral), float("nan"), "coarse")
        clock.resume("rigid")
    clock.pause()

    # affine, and how far toward it the rest shape goes
    clock.start("affine")
    affine = Affine.from_similarity(similarity)

    def fit_affine(regularization: float) -> Affine:
        fitted, used = affine_icp(coarse_neutral, coarse_normals, index, similarity, template_landmarks, landmarks,
                                  rigid_distance, options.affine_iterations, options.rigid_max_normal_angle,
                                  options.landmark_share, regularization, options.max_stretch,
                                  tolerance=options.convergence * face_size, landmark_weights=landmark_weights)
        iterations["affine"] += used
        return fitted

    if options.affine_iterations > 0:
        affine = fit_affine(options.affine_regularization)
    rest_fraction = 0.0 if options.rest_placement in ("similarity", "similarity_warp") else 1.0
    if options.rest_placement in ("affine", "warp"):
        if options.rest_affine_fraction is not None:
            rest_fraction = options.rest_affine_fraction
        elif options.rest_placement == "affine":
            rest_fraction = adaptive_rest_fraction(similarity, affine)
            if rest_fraction > 0 and options.stretched_affine_regularization is not None and options.affine_iterations:
                affine = fit_affine(options.stretched_affine_regularization)
    if options.affine_iterations > 0:
        clock.pause()
        yield RegistrationStep("affine", iterations["affine"], affine.apply(coarse_neutral), float("nan"), "coarse")
        clock.resume("affine")
    clock.pause()

    # coarse
    clock.start("coarse")
    target_curvature = None
    if options.curvature_filter and not index.is_points:
        target_curvature = gaussian_curvature(index.vertices, index.triangles)
    placement = blended_placement(similarity, affine, rest_fraction, template_landmarks.mean(axis=0))
    warped_rest = options.rest_placement in ("warp", "similarity_warp")
    # the coarse stage fits the head level when there is one (the face read off it), else the face
    use_head = options.coarse_extent == "head" and getattr(template, "head", None) is not None
    head_coverage = _head_coverage(template, placement, index, options, face_size) if use_head else 0.0
    unsure = options.head_unsure
    if use_head and unsure is not None and unsure[0] <= head_coverage < unsure[1]:
        clock.pause()
        result = yield from _closer_of_head_and_face(index, target_landmarks, template, options, landmark_weights,
                                                     face_size)
        return replace(result, head_coverage=head_coverage, flipped_normals=flipped, rest_expression=rest_expression)
    use_head = use_head and head_coverage >= options.head_min_coverage
    level = template.head if use_head else coarse
    level_neutral = np.asarray(level.neutral, dtype=np.float64)
    level_rest = placement.apply(level_neutral)
    coarse_fit = _LevelFit(level, level_rest, options, similarity.apply(level_neutral), landmark_weights)
    x_start = level_rest.copy()
    # the warp trusts the landmarks as the schedule's last (most detailed) coarse step does, and
    # only those of full weight (placed or confirmed, not proposals still to be checked); no warp
    # without a smoothness term (nothing would extend the landmarks' displacement)
    last = options.coarse_schedule[-1]
    warp_weight = options.landmark_warp * last.landmark_weight / max(last.stiffness, 1e-12)
    trusted = None if landmark_weights is None else landmark_weights >= 1.0
    if warp_weight > 0 and coarse_fit.parts and (trusted is None or trusted.any()):
        x_start = landmark_warp(coarse_fit, landmarks, warp_weight, trusted)
    if warped_rest:
        level_rest = x_start.copy()
        coarse_fit = _LevelFit(level, level_rest, options, similarity.apply(level_neutral), landmark_weights)
    head_steps = len(options.coarse_schedule) if not use_head or options.head_steps is None else options.head_steps
    # folds are repaired on the level fitted last (a head followed by face steps needs none); the
    # head reaches farther for its matches (its ears, neck and skull start farther off the target)
    level_options = options
    if use_head:
        level_options = replace(options, max_distance=max(options.max_distance, options.head_max_distance))
        if head_steps < len(options.coarse_schedule):
            level_options = replace(level_options, fold_repairs=0)
    steps = _fit_level_without_folds(coarse_fit, x_start, index, landmarks, options.coarse_schedule[:head_steps],
                                     "coarse", level_options, face_size, clock, target_curvature)
    if use_head:
        # the face level's rest: the placement, plus a warp's displacement carried from the head
        coarse_rest = _carry(template.head_to_coarse, placement.apply(coarse_neutral), level_rest,
                             placement.apply(level_neutral))
        steps = _carried(steps, template.head_to_coarse, coarse_rest, level_rest, "coarse")
    x_level, iterations["coarse"], residual = yield from steps
    to_dense = template.upsample
    if use_head:
        x_coarse = _carry(template.head_to_coarse, coarse_rest, x_level, level_rest)
        if head_steps < len(options.coarse_schedule):       # the detailed steps on the face alone
            face_fit = _LevelFit(coarse, coarse_rest, options, similarity.apply(coarse_neutral), landmark_weights)
            x_coarse, used, residual = yield from _fit_level_without_folds(
                face_fit, x_coarse, index, landmarks, options.coarse_schedule[head_steps:], "coarse", options,
                face_size, clock, target_curvature)
            iterations["coarse"] += used
            x_level, level_rest, level_neutral = x_coarse, coarse_rest, coarse_neutral
        else:
            to_dense = template.head_to_dense
    else:
        x_coarse = x_level
    clock.pause()

    # dense
    clock.start("dense")
    dense_rest = placement.apply(np.asarray(dense.neutral, dtype=np.float64))
    if warped_rest:
        dense_rest = dense_rest + to_dense @ (level_rest - placement.apply(level_neutral))
    x_dense = _carry(to_dense, dense_rest, x_level, level_rest)
    if options.dense and options.dense_schedule:
        dense_fit = _LevelFit(dense, dense_rest, options,
                              similarity.apply(np.asarray(dense.neutral, dtype=np.float64)), landmark_weights)
        x_dense, iterations["dense"], residual = yield from _fit_level_without_folds(
            dense_fit, x_dense, index, landmarks, options.dense_schedule, "dense", options, face_size, clock,
            target_curvature, release=options.landmark_release)
    if options.untangle_folds:
        from faceapp.core.folds import untangle

        x_dense, _ = untangle(x_dense, np.asarray(dense.neutral, dtype=np.float64), dense.triangles)
        if not (options.dense and options.dense_schedule):
            x_coarse, _ = untangle(x_coarse, coarse_neutral, coarse.triangles)
    clock.pause()

    residuals = np.linalg.norm(dense.landmark_positions(x_dense) - landmarks, axis=1) / face_size
    totals = clock.totals
    timings = {"rigid": totals.get("rigid", 0.0), "affine": totals.get("affine", 0.0),
               "nonrigid_coarse": totals.get("coarse", 0.0), "nonrigid_dense": totals.get("dense", 0.0)}
    matched = ()
    if options.match_openings and index.boundary_curves:
        holes = _hole_matches(_opening_loops(dense), x_dense, index)
        matched = tuple(name for name, hole in zip(dense.openings, holes) if hole is not None)
    return RegistrationResult(dense=x_dense, coarse=x_coarse, similarity=similarity, affine=affine,
                              iterations=iterations, timings_s=timings, landmark_residuals=residuals,
                              face_size=face_size, flipped_normals=flipped, residual=residual,
                              rest_fraction=rest_fraction, head_coverage=head_coverage, head_fitted=use_head,
                              matched_openings=matched, rest_expression=rest_expression)


def _closer_of_head_and_face(index, target_landmarks, template, options, landmark_weights, face_size: float):
    """Both fits of an unsure head coverage, the head's and the face mask's, from the start (on the
    already oriented ``index``); returns the one whose conformed template lies closer to the target
    (mean over covered vertices), with the iterations and times of both."""
    from faceapp.core.metrics import template_to_target_errors

    fits = {}
    extents = (("head", replace(options, head_min_coverage=0.0, head_unsure=None)),
               ("face", replace(options, coarse_extent="face", head_unsure=None)))
    for number, (extent, forced) in enumerate(extents):
        steps = register_iter(index, target_landmarks, template, forced, landmark_weights=landmark_weights)
        result = yield from restepped(steps, lambda step: replace(step, fit=(number, len(extents), extent)))
        errors, covered = template_to_target_errors(result.dense, index)
        fits[extent] = (float(errors[covered].mean() if covered.any() else errors.mean()) / face_size, result)
    kept = min(fits, key=lambda extent: fits[extent][0])
    both = [result for _, result in fits.values()]
    return replace(fits[kept][1], head_choice={extent: fit for extent, (fit, _) in fits.items()},
                   iterations={k: sum(r.iterations[k] for r in both) for k in both[0].iterations},
                   timings_s={k: sum(r.timings_s[k] for r in both) for k in both[0].timings_s})


def register(index: SurfaceIndex, target_landmarks, template, options: RegistrationOptions | None = None,
             on_step=None, *, landmark_weights=None) -> RegistrationResult:
    """Run :func:`register_iter` to the end (calling ``on_step(step)`` per iteration) and return its result."""
    from faceapp.core.steps import drain

    return drain(register_iter(index, target_landmarks, template, options, landmark_weights=landmark_weights),
                 on_step)
