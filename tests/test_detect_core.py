"""The geometry of landmark detection on arrays: views, back-projection, the view search.

The renderer and the 2D detector are replaced by a synthetic observer that "sees" a known
set of 3D points on a known surface (the detector's canonical face moved by a random
similarity) through ray-cast depth buffers, so the search, the roll/normal refinement and
the back-projection are checked against exact answers, without VTK or the model.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from faceapp.core.correspondence import SurfaceIndex
from faceapp.core.landmark_detection import (NoFaceFoundError, Observation, OrthoView, back_project,
                                             candidate_views, frame_target, map_landmarks, sample_depth,
                                             search_views)
from faceapp.io.detector import load_canonical_face


def test_view_project_unproject_round_trip():
    view = OrthoView.looking([1.0, 2.0, 3.0], [0.3, -0.2, -1.0], [0.0, 1.0, 0.0], 0.05, 200, 50.0)
    assert abs(view.forward @ view.up) < 1e-12
    np.testing.assert_allclose(np.cross(view.right, view.up), -view.forward, atol=1e-12)
    points = np.random.default_rng(0).normal(size=(30, 3)) * 3 + [1, 2, 3]
    pixels = view.project(points)
    np.testing.assert_allclose(view.unproject(pixels[:, :2], pixels[:, 2]), points, atol=1e-9)
    # image y grows downwards, x to the right
    above = view.project([view.center + view.up])[0]
    right = view.project([view.center + view.right])[0]
    assert above[1] < view.height / 2 and right[0] > view.width / 2


def test_view_rejects_up_parallel_to_forward():
    with pytest.raises(ValueError):
        OrthoView.looking([0, 0, 0], [0, 0, 1], [0, 0, 2], 1.0, 64, 10.0)


def test_back_project_uses_buffer_and_flags_occluded_points():
    view = OrthoView.looking([0, 0, 0], [0, 0, -1], [0, 1, 0], 0.1, 64, 20.0)
    depth = np.full((64, 64), 20.0)          # a wall through the centre, facing the camera
    depth[:, :8] = np.nan                     # background on the left
    points = np.array([[32.0, 32.0, 0.0], [40.0, 20.0, 0.0], [50.0, 50.0, 0.0],
                       [20.0, 30.0, 60.0],    # the detector says: 6 units behind the wall
                       [4.0, 30.0, 0.0]])     # on the background
    lifted = back_project(view, points, depth, tolerance=0.5)
    assert lifted.visible.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(lifted.positions[:3, 2], 0.0, atol=1e-9)
    # hidden points are placed at the detector's own depth relative to the visible ones
    assert lifted.positions[3, 2] == pytest.approx(-6.0)
    assert lifted.positions[4, 2] == pytest.approx(0.0)
    assert np.isnan(sample_depth(depth, [[-1.0, 3.0]])[0])


def test_candidate_views_cover_axes_with_orthogonal_ups():
    points = np.random.default_rng(1).normal(size=(500, 3)) * [3.0, 2.0, 1.0]
    points = points @ Rotation.from_euler("xyz", [20, 30, 40], degrees=True).as_matrix().T
    views = candidate_views(points)
    forwards = np.array([f for f, _ in views])
    for forward, up in views:
        assert abs(forward @ up) < 1e-9
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        assert np.max(forwards @ axis) > 0.999
    # the first views look along -Z, +Z (faces along +-Z are the most common), with +Y up
    np.testing.assert_allclose(views[0][0], [0, 0, -1])
    np.testing.assert_allclose(views[0][1], [0, 1, 0])
    assert 24 <= len(views) <= 48


def test_frame_target_ignores_a_few_strays_for_framing():
    rng = np.random.default_rng(2)
    points = np.vstack([rng.normal(size=(2000, 3)), [[100.0, 0, 0]]])
    center, radius, framing = frame_target(points)
    assert radius > 50 and framing < 5


def test_map_landmarks_is_a_weighted_sum():
    points = np.arange(30, dtype=float).reshape(10, 3)
    out = map_landmarks(points, [[1, 2], [5, 5]], [[0.25, 0.75], [1.0, 0.0]])
    np.testing.assert_allclose(out, [0.25 * points[1] + 0.75 * points[2], points[5]])
    with pytest.raises(ValueError):
        map_landmarks(points, [[1, 20]], [[0.5, 0.5]])


# ------------------------------------------------------------------ synthetic search
def _moved_canonical(seed: int, scale: float):
    import trimesh

    face = load_canonical_face()
    rotation = Rotation.random(random_state=seed).as_matrix()
    translation = np.random.default_rng(seed).uniform(-5, 5, 3) * scale
    vertices = scale * face.vertices @ rotation.T + translation
    return trimesh.Trimesh(vertices, face.triangles, process=False), rotation


def _synthetic_observer(target, min_frontality: float = 0.5):
    """Sees the target's own vertices as the 468 'detected' points when the view is frontal
    enough (``observe.face_out``: the face's outward axis), with a ray-cast depth buffer."""
    rays = target.ray  # embree when installed

    def observe(view: OrthoView):
        frontality = float(-observe.face_out @ view.forward)
        if frontality < min_frontality:
            return None
        cols, rows = np.meshgrid(np.arange(view.width) + 0.5, np.arange(view.height) + 0.5)
        pixels = np.stack([cols.ravel(), rows.ravel()], axis=1)
        origins = view.unproject(pixels, np.zeros(len(pixels)))
        locations, index, _ = rays.intersects_location(origins, np.tile(view.forward, (len(pixels), 1)),
                                                       multiple_hits=False)
        depth = np.full(len(pixels), np.nan)
        depth[index] = (locations - origins[index]) @ view.forward
        projected = view.project(target.vertices)
        points = np.column_stack([projected[:, :2], (projected[:, 2] - projected[:, 2].mean()) / view.pixel_size])
        return Observation(view=view, points=points, score=0.95 * frontality,
                           depth=depth.reshape(view.height, view.width))

    return observe


@pytest.mark.parametrize("seed,scale", [(3, 1.0), (8, 40.0)])
def test_search_finds_the_frontal_view_and_the_points(seed, scale):
    target, rotation = _moved_canonical(seed, scale)
    observe = _synthetic_observer(target)
    observe.face_out = rotation @ np.array([0.0, 0.0, 1.0])
    surface = SurfaceIndex(target.vertices, target.faces)
    result = search_views(observe, target.vertices, surface, load_canonical_face().vertices, size=96)
    view = result.estimate.observation.view
    face_up = rotation @ np.array([0.0, 1.0, 0.0])
    # refined to look straight at the face, roll corrected
    assert np.degrees(np.arccos(np.clip(-view.forward @ observe.face_out, -1, 1))) < 3.0
    assert np.degrees(np.arccos(np.clip(view.up @ face_up, -1, 1))) < 3.0
    assert result.refined
    size = np.linalg.norm(np.ptp(target.vertices, axis=0))
    errors = np.linalg.norm(result.positions - target.vertices, axis=1) / size
    # the visible face comes back to within a pixel or so; the hidden sides of the nose are
    # placed by the detector's depth and snapped to the surface
    assert np.median(errors) < 0.005
    assert np.percentile(errors, 90) < 0.02
    assert result.confidence.shape == (len(target.vertices),)
    assert 0.0 <= result.confidence.min() and result.confidence.max() <= 1.0
    assert np.median(result.confidence) > 0.5


def test_search_without_any_face_raises_a_clear_error():
    target, _ = _moved_canonical(4, 1.0)
    surface = SurfaceIndex(target.vertices, target.faces)
    with pytest.raises(NoFaceFoundError, match="no confident face"):
        search_views(lambda view: None, target.vertices, surface, load_canonical_face().vertices, size=64)
