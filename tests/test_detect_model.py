"""The shipped detector: model files, LiteRT inference, the MediaPipe graph around it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from faceapp import resources_dir
from faceapp.io.detector import (DETECTOR_MODEL, LANDMARK_MODEL, N_MESH_POINTS, DetectorError, FaceLandmarker,
                                 blazeface_anchors, file_sha256, load_canonical_face, load_face_landmarker,
                                 load_landmark_map)


@pytest.fixture(scope="module")
def ict_head(ict_dir):
    from faceapp.core.mesh import Mesh
    from faceapp.io.obj import parse_obj

    neutral, _ = parse_obj((ict_dir / "FaceXModel" / "generic_neutral_mesh.obj").read_text())
    fo = neutral.face_offsets
    faces = 11144  # face + head and neck (the skin), no eyes, teeth or lashes
    return Mesh(neutral.vertices, neutral.face_vertices[:fo[faces]], fo[:faces + 1])


@pytest.fixture(scope="module")
def frontal_image(ict_head):
    from faceapp.core.landmark_detection import OrthoView, frame_target
    from faceapp.io.render_views import ViewRenderer

    center, radius, framing = frame_target(ict_head.vertices[:11248])
    view = OrthoView.looking(center, [0, 0, -1], [0, 1, 0], 2.2 * framing / 256, 256, 1.5 * radius)
    with ViewRenderer(ict_head, size=256) as renderer:
        image, depth = renderer.render(view)
    return image, depth, view


def test_model_files_match_the_readme_checksums():
    folder = resources_dir() / "detector"
    readme = (folder / "README.md").read_text()
    for name in (DETECTOR_MODEL, LANDMARK_MODEL):
        assert file_sha256(folder / name) in readme, f"{name} differs from the checksum in README.md"
    assert "Apache License" in (folder / "LICENSE").read_text()


def test_anchor_layout_of_the_short_range_detector():
    anchors = blazeface_anchors()
    assert anchors.shape == (896, 2)
    assert anchors.min() > 0 and anchors.max() < 1
    # 16 x 16 cells with 2 anchors, then 8 x 8 cells with 6
    np.testing.assert_allclose(anchors[0], [0.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(anchors[512], [0.5 / 8, 0.5 / 8])


def test_detects_the_rendered_ict_face(frontal_image):
    image, depth, view = frontal_image
    found = load_face_landmarker()(image)
    assert found is not None
    assert found.points.shape == (N_MESH_POINTS, 3)
    assert found.detection > 0.7 and found.presence > 0.9
    # every point inside the image and on the drawn head
    xy = found.points[:, :2]
    assert xy.min() > 0 and xy.max() < image.shape[0]
    assert np.isfinite(depth[xy[:, 1].astype(int), xy[:, 0].astype(int)]).mean() > 0.97
    # the subject's right eye (Face Mesh 33) is on the image's left, the chin (152) below the nose tip (1)
    assert found.points[33, 0] < found.points[263, 0]
    assert found.points[152, 1] > found.points[1, 1]


def test_detection_follows_an_image_roll(frontal_image):
    from scipy import ndimage

    image, _, _ = frontal_image
    detector = load_face_landmarker()
    upright = detector(image)
    rolled = ndimage.rotate(image, 35, reshape=False, order=1)   # counter-clockwise on screen
    found = detector(rolled)
    assert found is not None
    eyes = found.points[263, :2] - found.points[33, :2]
    angle = np.degrees(np.arctan2(-eyes[1], eyes[0]))            # screen angle, y up
    assert angle == pytest.approx(35, abs=6)
    assert abs(found.roi[2] - np.radians(-35)) < np.radians(8)
    assert upright.roi[2] == pytest.approx(0, abs=np.radians(5))


def test_no_face_in_a_blank_image():
    assert load_face_landmarker()(np.full((200, 200, 3), 128, np.uint8)) is None


def test_missing_model_files_are_a_clear_error(tmp_path):
    with pytest.raises(DetectorError, match="model missing"):
        FaceLandmarker(tmp_path)


def test_bad_image_shapes_are_refused():
    with pytest.raises(ValueError):
        load_face_landmarker()(np.zeros((100, 100), np.uint8))


def test_canonical_face_and_landmark_map():
    canonical = load_canonical_face()
    assert canonical.n_vertices == N_MESH_POINTS
    landmark_map = load_landmark_map()
    assert len(landmark_map.names) == 44
    np.testing.assert_allclose(landmark_map.weights.sum(axis=1), 1.0, atol=1e-6)
    # every fitted landmark stays near its documented point on the canonical face (the map
    # refines definitions, it never jumps to another feature)
    document = json.loads((resources_dir() / "detector" / "landmark_map.json").read_text())
    v = canonical.vertices
    size = np.linalg.norm(np.ptp(v, axis=0))
    for row, entry in enumerate(document["landmarks"]):
        fitted = landmark_map.weights[row] @ v[landmark_map.indices[row]]
        documented = v[entry["documented"]].mean(axis=0)
        assert np.linalg.norm(fitted - documented) / size < 0.06, entry["name"]


def test_landmark_map_follows_the_template_order():
    from faceapp.io.template import load_template
    from faceapp.pipeline.propose import landmark_map_for_template

    template = load_template()
    landmark_map = landmark_map_for_template()
    assert landmark_map.names == tuple(template.landmark_names)
    np.testing.assert_array_equal(landmark_map.ict_vertices, template.landmark_ict_vertices)


def test_landmark_map_errors_are_clear(tmp_path):
    (tmp_path / "landmark_map.json").write_text('{"landmarks": [{"name": "a", "multipie": 1, "ict_vertex": 2, '
                                                '"mediapipe": [1, 999], "weights": [0.5, 0.5]}]}')
    with pytest.raises(DetectorError, match="out of range"):
        load_landmark_map(tmp_path)
    (tmp_path / "landmark_map.json").write_text("not json")
    with pytest.raises(DetectorError, match="landmark map"):
        load_landmark_map(tmp_path)
