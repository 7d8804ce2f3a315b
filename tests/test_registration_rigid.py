"""Rigid stage: Umeyama similarity, regularised affine fits, scaled ICP on a surface."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from faceapp.core.correspondence import SurfaceIndex
from faceapp.core.rigid import (Affine, Similarity, affine_from_points, affine_icp, affine_point_to_plane,
                                scaled_icp, similarity_from_points)


def _cloud(seed=0, count=60):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(count, 3)) * [3.0, 2.0, 1.0]


@pytest.mark.parametrize("scale", [0.1, 1.0, 37.0, 1000.0])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_similarity_recovers_a_known_transform_exactly(scale, seed):
    source = _cloud(seed)
    rotation = Rotation.random(random_state=seed).as_matrix()
    translation = np.array([5.0, -2.0, 40.0]) * scale
    target = scale * source @ rotation.T + translation
    fit = similarity_from_points(source, target)
    assert fit.scale == pytest.approx(scale, rel=1e-10)
    np.testing.assert_allclose(fit.rotation, rotation, atol=1e-10)
    np.testing.assert_allclose(fit.translation, translation, atol=1e-8 * scale)
    np.testing.assert_allclose(fit.apply(source), target, atol=1e-8 * scale)


def test_similarity_never_reflects_mirrored_input():
    source = _cloud(4)
    mirrored = source * [-1.0, 1.0, 1.0]
    fit = similarity_from_points(source, mirrored)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)
    assert fit.scale > 0
    # the best proper fit of a mirror image leaves a residual: it did not reproduce the reflection
    assert np.abs(fit.apply(source) - mirrored).max() > 0.1


def test_similarity_weights_and_inverse_and_matrix():
    source = _cloud(5)
    truth = Similarity(2.5, Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    target = truth.apply(source)
    target[:5] += 50.0                                   # outliers, weighted out
    weights = np.ones(len(source))
    weights[:5] = 0.0
    fit = similarity_from_points(source, target, weights)
    np.testing.assert_allclose(fit.matrix, truth.matrix, atol=1e-9)
    np.testing.assert_allclose(fit.inverse().apply(fit.apply(source)), source, atol=1e-9)
    np.testing.assert_allclose(Similarity.from_matrix(fit.matrix).matrix, fit.matrix, atol=1e-12)
    np.testing.assert_allclose(fit.compose(fit.inverse()).matrix, np.eye(4), atol=1e-9)


def test_similarity_refuses_collinear_and_bad_shapes():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        similarity_from_points(line, line)
    with pytest.raises(ValueError, match="shape"):
        similarity_from_points(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        similarity_from_points(np.eye(3)[:2], np.eye(3)[:2])


def test_affine_recovers_a_known_affine_and_stays_proper():
    source = _cloud(6)
    linear = np.array([[1.3, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.1]]) * 4.0
    target = source @ linear.T + [3.0, 4.0, 5.0]
    fit = affine_from_points(source, target)
    np.testing.assert_allclose(fit.linear, linear, atol=1e-9)
    mirrored = affine_from_points(source, source * [-1, 1, 1])
    assert np.linalg.det(mirrored.linear) > 0


def test_affine_regularisation_limits_stretch():
    source = _cloud(7)
    squash = source * [1.0, 1.0, 0.01]                  # a near-collapse of one axis
    prior = similarity_from_points(source, squash)
    fit = affine_from_points(source, squash, prior=prior, max_stretch=2.0)
    assert fit.singular_values.min() >= prior.scale / 2.0 * (1 - 1e-9)
    assert fit.singular_values.max() <= prior.scale * 2.0 * (1 + 1e-9)
    assert np.linalg.det(fit.linear) > 0


def test_affine_point_to_plane_recovers_an_affine_from_planes_and_landmarks():
    rng = np.random.default_rng(8)
    source = rng.normal(size=(400, 3))
    normals = rng.normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = Affine(np.array([[1.2, 0.1, 0.0], [0.0, 0.8, 0.0], [0.0, 0.2, 1.0]]), [1.0, 0.0, -2.0])
    target = truth.apply(source) + np.cross(normals, rng.normal(size=(400, 3))) * 0.0
    landmarks = source[:10]
    fit = affine_point_to_plane(source, target, normals, landmark_source=landmarks,
                                landmark_target=truth.apply(landmarks), regularization=0.0, max_stretch=10)
    np.testing.assert_allclose(fit.linear, truth.linear, atol=1e-8)
    np.testing.assert_allclose(fit.translation, truth.translation, atol=1e-8)


def _sphere_patch(radius=1.0):
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] > 0.2 * radius
    return sphere.vertices, sphere.faces[keep]


@pytest.mark.parametrize("scale", [0.01, 1.0, 250.0])
def test_scaled_icp_and_affine_icp_align_a_surface(scale):
    vertices, faces = _sphere_patch()
    rotation = Rotation.from_euler("y", 180, degrees=True).as_matrix()      # facing -Z
    truth = Similarity(scale, rotation, [3.0 * scale, 0.0, 1.0 * scale])
    index = SurfaceIndex(truth.apply(vertices), faces)
    used = np.unique(faces)
    points = vertices[used]
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    landmarks = points[::40]
    target_landmarks = truth.apply(landmarks)
    start = Similarity(scale * 1.05, Rotation.from_euler("y", 183, degrees=True).as_matrix(),
                       truth.translation + 0.02 * scale)
    fit, iterations = scaled_icp(points, normals, index, start, landmarks, target_landmarks,
                                 max_distance=0.3 * scale, iterations=30)
    assert iterations >= 1
    assert np.abs(fit.apply(points) - truth.apply(points)).max() < 2e-3 * scale
    affine, _ = affine_icp(points, normals, index, fit, landmarks, target_landmarks, max_distance=0.3 * scale)
    assert np.abs(affine.apply(points) - truth.apply(points)).max() < 5e-3 * scale


def test_landmark_weights_share_out_the_landmarks_weight_and_do_not_scale_it():
    """Proposed landmarks, all weighed 0.1 (by their confidence), pull the global fits as hard as
    placed ones; only their weights relative to each other count."""
    vertices, faces = _sphere_patch()
    index = SurfaceIndex(vertices * [1.0, 1.3, 1.0], faces)                 # the surface: stretched
    used = np.unique(faces)
    points = vertices[used]
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    landmarks = points[::40]
    target_landmarks = landmarks * [1.0, 1.3, 1.0] + 0.02                    # ... and the landmarks off it
    start = Similarity(1.0, np.eye(3), np.zeros(3))
    fits = {}
    for label, weights in (("placed", None), ("proposed", np.full(len(landmarks), 0.1)),
                           ("uneven", np.linspace(0.1, 1.0, len(landmarks)))):
        fits[label] = affine_icp(points, normals, index, start, landmarks, target_landmarks, max_distance=0.3,
                                 landmark_weights=weights)[0].apply(points)
    # measured: 6e-6 (rounding through the ICP rounds); 0.024 when the weights scaled the share
    np.testing.assert_allclose(fits["proposed"], fits["placed"], atol=1e-4)
    assert np.abs(fits["uneven"] - fits["placed"]).max() > 1e-3            # measured 0.005


def test_rest_placement_blends_from_similarity_to_affine_by_anisotropy():
    from faceapp.core.rigid import ANISOTROPIC_STRETCH, ISOTROPIC_STRETCH, adaptive_rest_fraction, blended_placement

    rotation = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    similarity = Similarity(37.0, rotation, [1.0, -2.0, 3.0])
    centre = np.array([0.3, 0.1, -0.2])

    def stretched(ratio):
        return Affine(similarity.linear @ np.diag([ratio, 1.0, 1.0]), similarity.translation)

    # even scaling relative to the similarity is no anisotropy: the similarity rest
    assert adaptive_rest_fraction(similarity, Affine(similarity.linear * 1.3, similarity.translation)) == 0.0
    assert adaptive_rest_fraction(similarity, stretched(ISOTROPIC_STRETCH - 0.01)) == 0.0
    assert adaptive_rest_fraction(similarity, stretched(ANISOTROPIC_STRETCH + 0.01)) == 1.0
    middle = [adaptive_rest_fraction(similarity, stretched(r)) for r in np.linspace(1.11, 1.19, 9)]
    assert np.all(np.diff(middle) > 0) and 0 < middle[0] < middle[-1] < 1
    # a squeeze counts as a stretch (the ratio of the extremes)
    assert adaptive_rest_fraction(similarity, stretched(1 / 1.3)) == 1.0

    affine = stretched(1.3)
    np.testing.assert_allclose(blended_placement(similarity, affine, 1.0, centre).matrix, affine.matrix)
    np.testing.assert_allclose(blended_placement(similarity, affine, 0.0, centre).matrix, similarity.matrix)
    half = blended_placement(similarity, affine, 0.5, centre)
    # stretches blend geometrically, the centre maps half way between its two images
    relative = np.linalg.svd(np.linalg.solve(similarity.linear, half.linear), compute_uv=False)
    np.testing.assert_allclose(sorted(relative), sorted([np.sqrt(1.3), 1.0, 1.0]), rtol=1e-9)
    np.testing.assert_allclose(half.apply(centre[None])[0],
                               0.5 * (similarity.apply(centre[None])[0] + affine.apply(centre[None])[0]))
