"""Automatic landmarks end to end: render, detect, back-project, map to the 44 (issue 7).

Truth: the template's landmarks are ICT vertices (``template.landmark_ict_vertices``), so on
an ICT-topology face (the neutral, or a new identity from the shared identity modes, never
one the landmark map was fitted on) the true 44 positions are known exactly. Errors are
fractions of the face size (the diagonal of the true landmarks' bounding box).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from faceapp.core.mesh import Mesh

HEAD_FACES = 11144   # ICT face + head and neck polygons (the skin)


@pytest.fixture(scope="module")
def ict(ict_dir):
    from faceapp.io.obj import parse_obj

    folder = ict_dir / "FaceXModel"
    neutral, _ = parse_obj((folder / "generic_neutral_mesh.obj").read_text())
    modes = [parse_obj((folder / f"identity{k:03d}.obj").read_text())[0].vertices - neutral.vertices
             for k in (0, 3, 6)]
    return neutral, np.stack(modes)


@pytest.fixture(scope="module")
def template():
    from faceapp.io.template import load_template

    return load_template()


def _head(neutral: Mesh, vertices) -> Mesh:
    fo = neutral.face_offsets
    return Mesh(vertices, neutral.face_vertices[:fo[HEAD_FACES]], fo[:HEAD_FACES + 1])


def _errors(positions, truth):
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    return np.linalg.norm(positions - truth, axis=1) / size


@pytest.fixture(scope="module")
def new_identity(ict):
    neutral, modes = ict
    vertices = neutral.vertices + np.einsum("k,kvd->vd", [1.2, -0.8, 0.9], modes)
    return _head(neutral, vertices), vertices


def test_ict_neutral_landmarks_land_on_the_true_ones(ict, template):
    from faceapp.pipeline.propose import propose_landmarks

    neutral, _ = ict
    proposal = propose_landmarks(_head(neutral, neutral.vertices), check=False)   # the detector alone
    assert proposal.names == tuple(template.landmark_names)
    assert set(proposal.sources) == {"detector"} and proposal.fit is None
    errors = _errors(proposal.positions, neutral.vertices[template.landmark_ict_vertices])
    # measured: median 0.6%, max 1.2% of the face size
    assert np.median(errors) < 0.015
    assert errors.max() < 0.05
    assert np.all((proposal.confidence >= 0) & (proposal.confidence <= 1))


def test_rotated_scaled_identity_gives_the_same_landmarks(new_identity, template):
    """Units and orientation do not matter: a new face in mm, Z up, turned 30 degrees."""
    from faceapp.pipeline.propose import propose_landmarks

    head, vertices = new_identity
    rotation = Rotation.from_euler("xz", [90, 30], degrees=True).as_matrix()
    moved = head.with_vertices(10.0 * vertices @ rotation.T + [400.0, -250.0, 75.0])
    truth = moved.vertices[template.landmark_ict_vertices]
    proposal = propose_landmarks(moved)
    errors = _errors(proposal.positions, truth)
    # measured: median 0.5%, max 2.2% of the face size
    assert np.median(errors) < 0.015
    assert errors.max() < 0.06
    nose = template.landmark_names.index("nose_tip")           # moved onto the nose's most protruding part
    assert proposal.sources[nose] == "geometry" and errors[nose] < 0.01


def test_landmarks_lie_on_the_surface(new_identity):
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.pipeline.propose import propose_landmarks

    head, _ = new_identity
    surface = SurfaceIndex.from_mesh(head)
    proposal = propose_landmarks(head, surface=surface)
    size = np.linalg.norm(np.ptp(proposal.positions, axis=0))
    assert surface.distances(proposal.positions).max() < 1e-6 * size
    # and so do all 468 detector points they come from
    assert surface.distances(proposal.detection.positions).max() < 1e-6 * size


def _sampled_cloud(new_identity, template, strays: int = 0):
    """40k points sampled uniformly on the new identity's head with 0.2% noise (of the face size),
    ``strays`` of them replaced by points anywhere in its bounding box: (points (m, 3), true landmarks)."""
    head, vertices = new_identity
    rng = np.random.default_rng(5)
    tris = head.vertices[head.triangles]
    area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    which = rng.choice(len(tris), 40_000, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(len(which))), rng.random(len(which))
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    truth = vertices[template.landmark_ict_vertices]
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    points = np.einsum("mk,mkd->md", bary, tris[which]) + rng.normal(0, 0.002 * size, (len(which), 3))
    if strays:
        which = rng.choice(len(points), strays, replace=False)
        points[which] = rng.uniform(points.min(axis=0), points.max(axis=0), (strays, 3))
    return points, truth


def test_point_cloud_of_a_face(new_identity, template):
    """A noisy point cloud of the head (no faces at all): splat rendering, snapping to points."""
    from faceapp.pipeline.propose import propose_landmarks

    points, truth = _sampled_cloud(new_identity, template)
    cloud = Mesh.points(points)
    proposal = propose_landmarks(cloud)
    errors = _errors(proposal.positions, truth)
    # measured: median 0.73%, max 1.44% of the face size (splats of the raw points: 1.8%, 5.7%)
    assert np.median(errors) < 0.012
    assert errors.max() < 0.03
    # every landmark is one of the cloud's points
    from scipy.spatial import cKDTree

    assert cKDTree(points).query(proposal.positions)[0].max() == 0.0


def test_cleaned_cloud_drops_strays_and_flattens_noise():
    """The cloud drawn for the detector: outliers left out, the noise across the surface removed."""
    from faceapp.core.geometry import cleaned_cloud

    rng = np.random.default_rng(3)
    plane = np.c_[rng.uniform(0, 1, (5000, 2)), np.zeros(5000)]
    noisy = plane + [0.0, 0.0, 1.0] * rng.normal(0, 0.004, (5000, 1))
    strays = rng.uniform([0, 0, 0.2], [1, 1, 1], (20, 3))
    kept, points, normals = cleaned_cloud(np.vstack([noisy, strays]))
    assert set(range(5000, 5020)).isdisjoint(kept) and len(kept) > 4950
    assert np.abs(points[:, 2]).std() < 0.3 * np.abs(noisy[:, 2]).std()
    assert np.abs(normals[:, 2]).min() > 0.95
    repeated = np.repeat(noisy[:100], 20, axis=0)          # each point 20 times: no typical spacing
    kept, points, normals = cleaned_cloud(repeated)
    assert len(kept) == len(repeated) and np.isfinite(points).all() and np.isfinite(normals).all()


def test_front_triangulation_keeps_the_front_layer_and_leaves_holes_open():
    from faceapp.core.geometry import front_triangulation

    grid = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0)), -1).reshape(-1, 2)
    hole = np.linalg.norm(grid - 20.0, axis=1) < 6.0
    front = np.c_[grid[~hole], np.zeros((~hole).sum())]
    back = np.c_[grid, np.full(len(grid), 10.0)]          # seen only through the hole
    points = np.vstack([front, back])
    visible, triangles = front_triangulation(points, np.full(len(points), 1.5), 2.0, 1.0)
    n_front = len(front)
    # the front layer, and behind the hole the back layer, not the back layer behind the front
    assert set(range(n_front)) <= set(visible)
    behind = visible[visible >= n_front] - n_front
    assert np.all(np.linalg.norm(grid[behind] - 20.0, axis=1) < 7.5)
    # no triangle joins the two layers across the hole's rim
    layer = (visible >= n_front)[triangles]
    assert np.all(layer.all(axis=1) | (~layer).all(axis=1))
    assert len(triangles) > 1.8 * (n_front - 80)


def test_point_cloud_with_outliers_detector_alone(new_identity, template):
    """A noisy cloud with 2% stray points, the detector alone: it reads the cleaned, smoothly shaded
    splats (drawn from the raw points: median 1.57%, max 3.36% of face size)."""
    from faceapp.pipeline.propose import propose_landmarks

    points, truth = _sampled_cloud(new_identity, template, strays=800)
    proposal = propose_landmarks(Mesh.points(points), check=False)
    errors = _errors(proposal.positions, truth)
    # measured: median 1.14%, max 2.50% of the face size
    assert np.median(errors) < 0.014
    assert errors.max() < 0.03


def test_cli_writes_a_valid_landmark_file(tmp_path, target_file, template):
    from faceapp.cli.main import main
    from faceapp.io.landmarks import read_landmarks

    out = tmp_path / "walt.json"
    assert main(["landmarks", str(target_file("walt-head")), "--out", str(out)]) == 0
    landmarks = read_landmarks(out, known_names=template.landmark_names)
    assert landmarks.names == tuple(template.landmark_names)
    assert set(landmarks.sources) <= {"detector+fit", "fit", "geometry"} and "detector+fit" in landmarks.sources
    assert landmarks.sources[template.landmark_names.index("nose_tip")] == "geometry"
    assert landmarks.confidence is not None and np.all((landmarks.confidence >= 0) & (landmarks.confidence <= 1))
    document = json.loads(out.read_text())
    assert document["proposal"]["method"] == "mediapipe-face-mesh-views+template-fit"
    assert document["proposal"]["flagged"] == [n for n, c in zip(landmarks.names, landmarks.confidence) if c < 0.5]
    # on the target's surface, in its own units
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(target_file("walt-head")).mesh
    size = np.linalg.norm(np.ptp(landmarks.positions, axis=0))
    assert SurfaceIndex.from_mesh(mesh).distances(landmarks.positions).max() < 1e-6 * size


def _ball(tmp_path):
    import trimesh

    from faceapp.io.meshes import save_mesh

    sphere = trimesh.creation.icosphere(3)
    path = tmp_path / "ball.obj"
    save_mesh(Mesh.from_triangles(sphere.vertices, sphere.faces), path)
    return path


def test_cli_detector_only_fails_cleanly_without_a_face(tmp_path, capsys):
    from faceapp.cli.main import main

    path = _ball(tmp_path)
    out = tmp_path / "ball.json"
    assert main(["landmarks", str(path), "--out", str(out), "--detector-only"]) == 1
    message = capsys.readouterr().err.strip()
    assert message.startswith("faceapp: error:") and "no confident face" in message
    assert "\n" not in message
    assert not out.exists()


def test_cli_without_a_face_falls_back_and_flags_everything(tmp_path, capsys, template):
    """No face on a ball: the geometric fallback still places the 44 (a template fitted to the
    ball), every one flagged for checking, and says so."""
    from faceapp.cli.main import main
    from faceapp.io.landmarks import read_landmarks

    path = _ball(tmp_path)
    out = tmp_path / "ball.json"
    assert main(["landmarks", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "no face detected" in printed and "check 44" in printed
    landmarks = read_landmarks(out, known_names=template.landmark_names)
    assert landmarks.sources == ("fit",) * 44
    assert landmarks.confidence.max() < 0.5


@pytest.mark.slow
def test_a_face_found_upside_down_is_turned_the_right_way_up(template):
    """A face with its jaw open and smiling, in a random orientation: the view search first finds
    it upside down (the open mouth read as eyes; every landmark then 50-80% of the face size off,
    and the geometric check agreed). The kept view turned over detects better and is kept."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import ground_truth

    from faceapp.pipeline.propose import propose_landmarks

    case = ground_truth.make_case("posed5_jaw8smile_rot", template)
    proposal = propose_landmarks(case.mesh, template=template)
    errors = np.linalg.norm(proposal.positions - case.true_landmarks, axis=1) / case.face_size
    assert any("found upside down" in line for line in proposal.report), proposal.report
    assert np.median(errors) < 0.01 and errors.max() < 0.03
