"""The optional registration terms: deformation gradients, the landmark warp, rest placements."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from faceapp.core import metrics
from faceapp.core.correspondence import SurfaceIndex
from faceapp.core.rigid import stretch_ratio
from faceapp.core.nonrigid import (REST_PLACEMENTS, RegistrationOptions, _LevelFit, deformation_gradient_operator,
                                   landmark_warp, register, triangle_pairs)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import ground_truth  # noqa: E402


@pytest.fixture(scope="module")
def case(template):
    return ground_truth.make_case("remesh5k_A", template)


def test_deformation_gradients_of_an_affine_map_are_its_matrix(template):
    level = template.coarse
    rest = np.asarray(level.neutral, dtype=np.float64)
    triangles = np.asarray(level.triangles, dtype=np.int64)
    operator, fourth, area = deformation_gradient_operator(rest, triangles)
    t, n = len(triangles), len(rest)
    assert operator.shape == (3 * t, n + t) and fourth.shape == (t, 3) and area.shape == (t,)
    rng = np.random.default_rng(4)
    matrix = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    z = np.vstack([rest @ matrix.T + rng.standard_normal(3), fourth @ matrix.T])
    gradients = (operator @ z).reshape(t, 3, 3)                   # rows of T_i^T times the mean edge
    mean_edge = np.mean(np.linalg.norm(rest[triangles[:, [1, 2, 0]]] - rest[triangles], axis=2))
    np.testing.assert_allclose(gradients / mean_edge, np.broadcast_to(matrix.T, (t, 3, 3)), atol=1e-8)
    # the rest shape itself has identity gradients
    rest_gradients = (operator @ np.vstack([rest, fourth])).reshape(t, 3, 3) / mean_edge
    np.testing.assert_allclose(rest_gradients, np.broadcast_to(np.eye(3), (t, 3, 3)), atol=1e-8)


def test_triangle_pairs_share_an_edge_or_a_vertex():
    triangles = np.array([[0, 1, 2], [1, 3, 2], [3, 4, 2], [5, 6, 4]])
    np.testing.assert_array_equal(triangle_pairs(triangles, "edge"), [[0, 1], [1, 2]])
    np.testing.assert_array_equal(triangle_pairs(triangles, "vertex"), [[0, 1], [0, 2], [1, 2], [2, 3]])
    with pytest.raises(ValueError, match="kind"):
        triangle_pairs(triangles, "face")


def test_landmark_warp_moves_the_template_smoothly_onto_its_landmarks(template):
    level = template.coarse
    rest = np.asarray(level.neutral, dtype=np.float64) * 7.0          # any units
    fit = _LevelFit(level, rest, RegistrationOptions())
    landmarks = level.landmark_positions(rest)
    size = float(np.linalg.norm(landmarks.max(axis=0) - landmarks.min(axis=0)))
    # landmarks already in place: nothing moves; all moved by one offset: everything moves by it
    np.testing.assert_allclose(landmark_warp(fit, landmarks, 100.0), rest, atol=1e-6 * size)
    offset = np.array([0.02, -0.01, 0.03]) * size
    np.testing.assert_allclose(landmark_warp(fit, landmarks + offset, 100.0), rest + offset, atol=1e-6 * size)
    # one landmark moved (weight 100 nearly interpolates): it gets there, the others stay; one inside
    # the landmarks' hull hardly moves the rim (one on the hull, e.g. an outer brow, tilts the
    # surface beyond it: the warp extrapolates its displacement linearly toward the rim)
    k = list(template.landmark_names).index("nose_bridge_lower")
    moved = landmarks.copy()
    moved[k] += 0.03 * size * np.array([0.0, 0.0, 1.0])
    warped = landmark_warp(fit, moved, 100.0)
    reached = np.linalg.norm(level.landmark_positions(warped) - moved, axis=1) / size
    assert reached.max() < 0.002
    rim_move = np.linalg.norm(warped[level.rim] - rest[level.rim], axis=1).max() / size
    assert rim_move < 0.1 * 0.03


@pytest.mark.parametrize("placement", [p for p in REST_PLACEMENTS if p != "affine"])
def test_every_rest_placement_fits(case, template, placement):
    options = RegistrationOptions(rest_placement=placement, landmark_warp=100.0, dense=False)
    result = register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template, options)
    error = metrics.correspondence_errors(result.coarse, case.true_positions["coarse"]) / case.face_size
    assert np.percentile(error, 95) < 0.05


def test_deformation_gradient_terms_fit_too(case, template):
    options = RegistrationOptions(smoothness="none", deformation_smoothness=1.0, deformation_identity=0.01,
                                  dense=False)
    result = register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template, options)
    error = metrics.correspondence_errors(result.coarse, case.true_positions["coarse"]) / case.face_size
    assert np.percentile(error, 95) < 0.05


def test_new_options_are_validated():
    with pytest.raises(ValueError, match="rest_placement"):
        RegistrationOptions(rest_placement="cylinder")
    with pytest.raises(ValueError, match="deformation_pairs"):
        RegistrationOptions(deformation_pairs="face")
    with pytest.raises(ValueError, match="non-negative"):
        RegistrationOptions(deformation_smoothness=-1.0)
    with pytest.raises(ValueError, match="boundary_rows"):
        RegistrationOptions(boundary_rows="two_sided")
    with pytest.raises(ValueError, match="landmark_release"):
        RegistrationOptions(landmark_release=2.0)
    with pytest.raises(ValueError, match="stretched_affine_regularization"):
        RegistrationOptions(stretched_affine_regularization=-0.1)
    with pytest.raises(ValueError, match="proposed_landmark_weight"):
        RegistrationOptions(proposed_landmark_weight=0.0)


def test_proposed_landmarks_weigh_less_than_placed_ones(case, template):
    """A proposal's landmarks (with a confidence) pull ``proposed_landmark_weight`` times their
    confidence squared, at least the floor; a file without confidences (placed) pulls fully."""
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.core.nonrigid import landmark_confidence_weights
    from faceapp.pipeline.register import run_registration

    np.testing.assert_allclose(landmark_confidence_weights([1.0, 0.8, 0.2, np.nan], 0.1, 0.25),
                               [0.25, 0.16, 0.1, 0.25])
    names = tuple(template.landmark_names)
    options = RegistrationOptions(dense=False)
    placed = run_registration(case.mesh, LandmarkSet(names, case.landmarks), options, template)
    proposed = run_registration(case.mesh, LandmarkSet(names, case.landmarks, confidence=np.ones(len(names))),
                                options, template)
    assert placed.report["landmarks"]["weights"] is None
    assert proposed.report["landmarks"]["weights"]["mean"] == pytest.approx(0.25)
    assert not np.allclose(placed.result.coarse, proposed.result.coarse)
    # a proposal the user corrected: the landmark he moved (source "user") weighs fully
    sources = ("detector+fit",) * (len(names) - 1) + ("user",)
    corrected = run_registration(case.mesh, LandmarkSet(names, case.landmarks, confidence=np.ones(len(names)),
                                                        sources=sources), options, template)
    weights = corrected.report["landmarks"]["weights"]
    assert weights["below_one"] == len(names) - 1 and weights["mean"] == pytest.approx((0.25 * 43 + 1) / 44)



def test_the_warp_uses_only_landmarks_of_full_weight(case, template):
    """Proposed landmarks (weight < 1, still to be checked) do not shape the rest; placed ones do."""
    index = SurfaceIndex.from_mesh(case.mesh)
    options = RegistrationOptions(dense=False, rest_placement="warp")
    unwarped = RegistrationOptions(dense=False, rest_placement="warp", landmark_warp=0.0)
    half = np.full(len(case.landmarks), 0.5)
    np.testing.assert_array_equal(register(index, case.landmarks, template, options, landmark_weights=half).coarse,
                                  register(index, case.landmarks, template, unwarped, landmark_weights=half).coarse)
    full = np.ones(len(case.landmarks))
    warped = register(index, case.landmarks, template, options, landmark_weights=full).coarse
    assert np.abs(warped - register(index, case.landmarks, template, unwarped, landmark_weights=full).coarse).max() \
        > 1e-3 * case.face_size
    np.testing.assert_array_equal(warped, register(index, case.landmarks, template, options).coarse)


def test_a_stretched_face_gets_its_affine_refitted_with_a_weaker_pull(case, template):
    """The adaptive rest refits a stretched face's affine closer to its true stretch; a face of
    the template's proportions (rest = the similarity) keeps the regularised fit."""
    stretched = ground_truth.make_case("stretch_y_A", template)
    index = SurfaceIndex.from_mesh(stretched.mesh)
    refitted = register(index, stretched.landmarks, template, RegistrationOptions(dense=False))
    held = register(index, stretched.landmarks, template,
                    RegistrationOptions(dense=False, stretched_affine_regularization=None))
    assert refitted.rest_fraction == held.rest_fraction == 1.0
    rest = np.c_[template.coarse.neutral, np.ones(len(template.coarse.neutral))]
    true_linear = np.linalg.lstsq(rest, stretched.true_positions["coarse"], rcond=None)[0][:3].T
    truth = stretch_ratio(refitted.similarity, true_linear)
    assert abs(stretch_ratio(refitted.similarity, refitted.affine.linear) - truth) < \
        0.5 * abs(stretch_ratio(held.similarity, held.affine.linear) - truth)
    assert refitted.iterations["affine"] > held.iterations["affine"]

    normal = [register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template,
                       RegistrationOptions(dense=False, stretched_affine_regularization=value))
              for value in (0.03, None)]
    assert normal[0].rest_fraction == 0.0
    np.testing.assert_array_equal(normal[0].affine.linear, normal[1].affine.linear)
