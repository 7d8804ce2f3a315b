"""The detector's build tools: the landmark-map fit and the model fetch check (no network)."""

from __future__ import annotations

import json
import shutil

import numpy as np

from faceapp import resources_dir
from faceapp.io.detector import load_canonical_face


def test_fit_entry_recovers_a_known_barycentric_point():
    """Training faces whose landmark is a fixed barycentric point of one detector triangle
    (plus a little noise) give back that triangle and those weights."""
    from faceapp.tools.fit_landmark_map import fit_entry

    canonical = load_canonical_face()
    triangles = canonical.triangles
    rng = np.random.default_rng(0)
    faces = []
    for _ in range(6):
        # each training face: the canonical face stretched and moved a little
        linear = np.eye(3) + rng.normal(0, 0.08, (3, 3))
        faces.append(canonical.vertices @ linear.T + rng.normal(0, 1, 3))
    points = np.stack(faces)
    target_triangle = triangles[np.flatnonzero(np.any(triangles == 105, axis=1))[0]]
    weights = np.array([0.2, 0.5, 0.3])
    truth = np.einsum("k,fkd->fd", weights, points[:, target_triangle]) + rng.normal(0, 1e-3, (6, 3))
    sizes = np.linalg.norm(np.ptp(points, axis=1), axis=1)
    # searched from a documented point two rings away at most
    tri, fitted, error = fit_entry(points, truth, sizes, triangles, [105])
    assert sorted(tri.tolist()) == sorted(target_triangle.tolist())
    order = [list(tri).index(v) for v in target_triangle]
    np.testing.assert_allclose(fitted[order], weights, atol=0.01)
    assert error < 1e-3


def test_map_file_round_trips_through_its_formatter():
    from faceapp.tools.fit_landmark_map import format_landmark_map

    text = (resources_dir() / "detector" / "landmark_map.json").read_text()
    document = json.loads(text)
    assert json.loads(format_landmark_map(document)) == document


def test_fetch_check_verifies_and_detects_a_modified_model(tmp_path):
    from faceapp.tools.fetch_detector import MEMBERS, check

    folder = resources_dir() / "detector"
    assert check(folder) == []
    for name in MEMBERS:
        shutil.copy(folder / name, tmp_path / name)
    assert check(tmp_path) == []
    with open(tmp_path / "face_landmark.tflite", "r+b") as stream:
        stream.seek(1000)
        stream.write(b"\x00\x01\x02\x03")
    assert check(tmp_path) == ["face_landmark.tflite"]
    (tmp_path / "face_detection_short_range.tflite").unlink()
    assert set(check(tmp_path)) == set(MEMBERS)
