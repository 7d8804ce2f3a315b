"""The geometric fallback, the fit check and the re-fit of the landmark proposal (issue 7).

Truth as in ``test_detect_propose.py``: on an ICT-topology face (a new identity from the
shared identity modes) the template's 44 landmarks are ICT vertices, so their true positions
are known exactly; on the shared targets the hand-checked files in ``tests/data/landmarks``.
Errors are fractions of the face size (the diagonal of the true landmarks' bounding box).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from faceapp.core.mesh import Mesh

HEAD_FACES = 11144   # ICT face + head and neck polygons (the skin)


@pytest.fixture(scope="module")
def template():
    from faceapp.io.template import load_template

    return load_template()


@pytest.fixture(scope="module")
def identity(ict_dir, template):
    """A new face (not one the landmark map was fitted on), in mm, Z up, turned 25 degrees."""
    from faceapp.io.obj import parse_obj

    folder = ict_dir / "FaceXModel"
    neutral, _ = parse_obj((folder / "generic_neutral_mesh.obj").read_text())
    modes = [parse_obj((folder / f"identity{k:03d}.obj").read_text())[0].vertices - neutral.vertices
             for k in (1, 4, 8)]
    vertices = neutral.vertices + np.einsum("k,kvd->vd", [-1.0, 1.1, 0.7], modes)
    rotation = Rotation.from_euler("xy", [90, 25], degrees=True).as_matrix()
    vertices = 10.0 * vertices @ rotation.T + [120.0, -40.0, 300.0]
    fo = neutral.face_offsets
    head = Mesh(vertices, neutral.face_vertices[:fo[HEAD_FACES]], fo[:HEAD_FACES + 1])
    return head, vertices[template.landmark_ict_vertices]


def _errors(positions, truth):
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    return np.linalg.norm(positions - truth, axis=1) / size


def _never_a_face(view):
    """An observer whose detector finds nothing in any view."""
    return None


def test_fallback_when_no_view_finds_a_face(identity, template):
    """The detector fails on every view: the template fitted from geometry alone places all 44."""
    from faceapp.pipeline.propose import propose_landmarks

    head, truth = identity
    proposal = propose_landmarks(head, observer=_never_a_face, template=template)
    assert proposal.detection is None and proposal.method == "template-fit"
    assert proposal.sources == ("fit",) * 44
    assert proposal.names == tuple(template.landmark_names)
    errors = _errors(proposal.positions, truth)
    # measured: median 0.6%, max 2.4% of the face size
    assert np.median(errors) < 0.015
    assert errors.max() < 0.05
    assert np.all((proposal.confidence > 0) & (proposal.confidence <= 1))
    assert any("no detection" in line for line in proposal.report)
    # written out, the file says where each landmark came from
    landmark_set = proposal.landmark_set()
    assert landmark_set.sources == ("fit",) * 44
    assert landmark_set.extras["proposal"]["method"] == "template-fit"


def test_detector_switched_off_on_a_partial_point_cloud(identity, template):
    """A scan of the front of the face only (the back of the head missing), no faces, noise."""
    from faceapp.pipeline.propose import propose_landmarks

    head, truth = identity
    rng = np.random.default_rng(11)
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    tris = head.vertices[head.triangles]
    area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    which = rng.choice(len(tris), 60_000, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(len(which))), rng.random(len(which))
    points = np.einsum("mk,mkd->md", np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1), tris[which])
    # the face's forward axis: the template's +Z through the same rotation as the identity
    forward = Rotation.from_euler("xy", [90, 25], degrees=True).as_matrix() @ [0.0, 0.0, 1.0]
    front = (points - truth.mean(axis=0)) @ forward > -0.25 * size
    cloud = Mesh.points(points[front] + rng.normal(0, 0.002 * size, (int(front.sum()), 3)))
    proposal = propose_landmarks(cloud, detector=False, template=template)
    assert proposal.sources == ("fit",) * 44
    errors = _errors(proposal.positions, truth)
    # measured: median 0.7%, max 3.3% of the face size
    assert np.median(errors) < 0.02
    assert errors.max() < 0.06
    from scipy.spatial import cKDTree

    assert cKDTree(cloud.vertices).query(proposal.positions)[0].max() == 0.0   # on the cloud's points


def test_fallback_on_a_stylised_head(target_file, template, repo_root):
    """brucewick (a cartoon ogre) from geometry alone, against its hand-checked file: a rough
    placement, and the landmarks that are far off are flagged."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.propose import propose_landmarks

    mesh = load_mesh(target_file("brucewick")).mesh
    truth = read_landmarks(repo_root / "tests" / "data" / "landmarks" / "brucewick.json").as_array(
        template.landmark_names)
    proposal = propose_landmarks(mesh, detector=False, template=template)
    errors = _errors(proposal.positions, truth)
    # measured: median 7.1%, max 14.9% (the cartoon's eyes sit lower and wider than a human's)
    assert np.median(errors) < 0.09
    assert not np.any((errors > 0.10) & (proposal.confidence >= 0.5))
    assert len(proposal.flagged) > 22          # a cartoon fitted by a human template: mostly "check"


def _vertex_cloud_proposal(target_file, repo_root, template, folder):
    """The proposal for a shared target's mesh vertices given as a point cloud, and its errors
    against the target's hand-checked landmarks."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.pipeline.propose import propose_landmarks

    mesh = load_mesh(target_file(folder)).mesh
    truth = read_landmarks(repo_root / "tests" / "data" / "landmarks" / f"{folder}.json").as_array(
        template.landmark_names)
    proposal = propose_landmarks(Mesh.points(mesh.vertices), template=template)
    return proposal, _errors(proposal.positions, truth)


def test_a_detector_fooled_by_a_cloud_gives_way_to_the_geometric_fit(target_file, template, repo_root):
    """nefertiti's 50k vertices as a point cloud: the best "face" the detector finds on its
    renderings fits the template badly; the geometric fit, far better, replaces it (the detection's
    fit alone: median 135% of face size off)."""
    proposal, errors = _vertex_cloud_proposal(target_file, repo_root, template, "nefertiti")
    assert any("replace the detection" in line for line in proposal.report)
    assert proposal.detection_rejected and proposal.detection is None and proposal.method == "template-fit"
    assert proposal.extras()["detection_rejected"] is True
    assert set(proposal.sources) == {"fit"}
    # measured: median 2.3% of the face size
    assert np.median(errors) < 0.03
    assert not np.any((errors > 0.10) & (proposal.confidence >= 0.5))


def test_a_sparse_cloud_is_drawn_as_its_front_surface(target_file, template, repo_root):
    """old-man-max's 5k vertices as a point cloud: splats that wide hide the eyes and lips (the
    detector then found no face that fits: median 81%, or 3.0% by the geometric fit); the views'
    triangulated front points show them (measured: median 2.3%, max 5.1% of the face size)."""
    proposal, errors = _vertex_cloud_proposal(target_file, repo_root, template, "old-man-max")
    assert "detector+fit" in proposal.sources
    assert np.median(errors) < 0.026
    assert not np.any((errors > 0.10) & (proposal.confidence >= 0.5))


def test_fit_check_corrects_a_displaced_detector_landmark(target_file, template, repo_root):
    """A detector landmark far off (but claimed confident) disagrees with the fit: flagged, and
    the fit's position is near the truth."""
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.landmark_fit import combine_landmarks, landmark_fit
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(target_file("walt-head")).mesh
    truth = read_landmarks(repo_root / "tests" / "data" / "landmarks" / "walt-head.json").as_array(
        template.landmark_names)
    index = SurfaceIndex.from_mesh(mesh)
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    detected = truth.copy()
    corner = template.landmark_names.index("mouth_corner_L")
    detected[corner] = index.closest(truth[corner:corner + 1] + [0.0, 0.12 * size, 0.0]).points[0]  # up the cheek
    confidence = np.full(44, 0.9)
    confidence[corner] = 0.3        # ... and rated unsure: it hardly pulls
    fit = landmark_fit(index, template, detected, confidence ** 2)
    positions, combined, sources = combine_landmarks(detected, confidence, fit)
    assert sources[corner] == "fit" and sources[0] == "detector+fit"
    assert _errors(positions, truth)[corner] < 0.04          # 11.6% -> 2.4%: back near the true corner
    confidence[corner] = 0.9        # claimed confident, yet it disagrees with the rest: flagged
    fit = landmark_fit(index, template, detected, confidence ** 2)
    _, combined, _ = combine_landmarks(detected, confidence, fit)
    assert combined[corner] < 0.5                            # measured 0.09 (median 0.80)
    assert np.median(combined) > 0.7


@pytest.mark.parametrize("name", ["walt-head", "ict-identity"])
def test_a_nose_tip_proposed_up_the_bridge_moves_to_the_nose_s_most_protruding_part(name, identity, target_file,
                                                                                     template, repo_root):
    """The detector (on renderings of stylised noses) and the fit put walt-head's nose tip 4.4% of
    the face size up the bridge; the geometry of the nose puts it back (also on a new ICT face in
    mm, Z up and turned, whose true nose tip is the template's own landmark, proposed 2% off)."""
    from faceapp.core.landmark_fit import nose_tip_on_geometry
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh

    if name == "ict-identity":
        mesh, truth = identity
        off, allowed = 0.02, 0.006
    else:
        mesh = load_mesh(target_file(name)).mesh
        truth = read_landmarks(repo_root / "tests" / "data" / "landmarks" / f"{name}.json").as_array(
            template.landmark_names)
        off, allowed = 0.044, 0.025   # measured 2.1% (1.3% from the hand-placed tip itself: that is the
        #                               most protruding point, the template's landmark lies off its own)
    nose = template.landmark_names.index("nose_tip")
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    up = truth[template.landmark_names.index("nose_bridge_top")] - truth[nose]
    proposed = truth.copy()
    proposed[nose] = truth[nose] + off * size * up / np.linalg.norm(up)
    tip = nose_tip_on_geometry(mesh.vertices, proposed, template.dense.landmark_positions(),
                               template.dense.neutral, nose)
    assert np.linalg.norm(tip - truth[nose]) / size < allowed
    far = proposed.copy()
    far[nose] = truth[nose] + 10 * size * up / np.linalg.norm(up)   # no target point near: no move
    assert nose_tip_on_geometry(mesh.vertices, far, template.dense.landmark_positions(),
                                template.dense.neutral, nose) is None


def test_combined_confidence_follows_agreement():
    from faceapp.core.landmark_fit import LandmarkFit, combine_landmarks
    from faceapp.core.rigid import Similarity

    fitted = np.zeros((4, 3))
    fitted[:, 0] = np.arange(4) * 10.0            # face size 30
    fit = LandmarkFit(positions=fitted, vertices=np.zeros((1, 3)), residual=np.zeros(4), face_size=30.0,
                      score=0.0, start=Similarity())
    detected = fitted + [[0, 0.1, 0], [0, 3.0, 0], [0, 3.0, 0], [0, 0.1, 0]]
    c_det = np.array([0.95, 0.95, 0.1, 0.1])
    positions, confidence, sources = combine_landmarks(detected, c_det, fit)
    assert np.array_equal(positions, fitted)
    assert sources == ("detector+fit", "detector+fit", "fit", "fit")
    assert confidence[0] > 0.9                    # confident and agreeing
    assert confidence[1] < 0.5                    # confident, 10% off the fit: check it
    assert confidence[2] == pytest.approx(confidence[3], abs=0.1)    # unsure: about the fit's own
    assert 0.5 < confidence[3] <= 0.7


def test_fit_options_rest_on_the_affine_placement_unless_told():
    from faceapp.core.landmark_fit import fit_options
    from faceapp.core.nonrigid import RegistrationOptions

    for weight in (1.0, 0.0):
        options = fit_options(weight)
        assert options.rest_affine_fraction == 1.0 and options.rest_placement == "affine"
        assert not options.dense
    assert fit_options(base=RegistrationOptions(rest_affine_fraction=0.25)).rest_affine_fraction == 0.25


def test_refine_proposal_carries_the_neighbours_along(identity, template):
    """The proposed mouth is 6% too low; the user drags both mouth corners to their true place:
    the other lip landmarks follow, the eyes and brows stay where they were."""
    from faceapp.core.correspondence import SurfaceIndex
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.pipeline.propose import refine_proposal

    head, truth = identity
    index = SurfaceIndex.from_mesh(head)
    names = template.landmark_names
    size = np.linalg.norm(truth.max(axis=0) - truth.min(axis=0))
    up = Rotation.from_euler("xy", [90, 25], degrees=True).as_matrix() @ [0.0, 1.0, 0.0]
    mouth = np.array([n.startswith(("lip_", "mouth_")) for n in names])
    proposed = truth.copy()
    proposed[mouth] = index.closest(truth[mouth] - 0.06 * size * up).points
    confidence = np.where(mouth, 0.9, 0.95)     # a confidently wrong mouth
    landmarks = LandmarkSet(names=names, positions=proposed, confidence=confidence,
                            sources=("detector+fit",) * 44)
    corners = ("mouth_corner_L", "mouth_corner_R")
    fixed = landmarks
    for name in corners:
        fixed = fixed.with_position(name, truth[names.index(name)])
    refined = refine_proposal(head, fixed, corners, surface=index, template=template)
    assert refined.names == tuple(names)
    for name in corners:
        k = names.index(name)
        assert np.array_equal(refined.positions[k], truth[k])
        assert refined.sources[k] == "user" and refined.confidence[k] == 1.0
    others = mouth & ~np.isin(np.array(names), corners)
    before = _errors(proposed, truth)
    after = _errors(refined.positions, truth)
    # measured: the other 10 lip landmarks' mean error 6.5% -> 0.5%, each moved up >= 5.1%;
    # eyes and brows changed by at most 0.8%
    assert after[others].mean() < 0.3 * before[others].mean()
    moved_up = (refined.positions[others] - proposed[others]) @ up
    assert np.all(moved_up > 0.02 * size)                   # every one moved up, with the corners
    far = np.array([n.startswith(("eye_", "brow_")) for n in names])
    assert np.abs(after[far] - before[far]).max() < 0.02
    assert set(refined.sources) == {"user", "fit"}
    assert sorted(refined.extras["refined"]["fixed"]) == sorted(corners)


def test_refine_proposal_refuses_bad_input(identity, template):
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.errors import LandmarkError
    from faceapp.pipeline.propose import refine_proposal

    head, truth = identity
    names = template.landmark_names
    partial = LandmarkSet(names=names[:40], positions=truth[:40])
    with pytest.raises(LandmarkError, match="4 landmark"):
        refine_proposal(head, partial, [], template=template)
    with pytest.raises(LandmarkError, match="unknown"):
        refine_proposal(head, LandmarkSet(names=names, positions=truth), ["nose_tipp"], template=template)


def test_resolve_landmarks_reads_a_file_or_proposes(identity, template, tmp_path):
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.io.landmarks import write_landmarks
    from faceapp.pipeline.propose import landmark_report, resolve_landmarks

    head, truth = identity
    path = write_landmarks(tmp_path / "lm.json", LandmarkSet(names=template.landmark_names, positions=truth))
    from_file = resolve_landmarks(head, str(path), template=template)
    assert np.allclose(from_file.positions, truth)
    assert landmark_report(from_file) == {"method": "file", "flagged": []}
    auto = resolve_landmarks(head, "auto", template=template, observer=_never_a_face)
    report = landmark_report(auto)
    assert report["method"] == "template-fit"
    assert report["sources"] == {n: "fit" for n in template.landmark_names}
    assert report["source_counts"] == {"fit": 44}
    assert set(report["confidence"]) == set(template.landmark_names)
    json.dumps(report)


@pytest.mark.slow
def test_cli_register_auto_reports_the_path_of_every_landmark(tmp_path, target_file, template, monkeypatch):
    """``faceapp register TARGET --landmarks auto`` proposes, fits and writes a report that says
    how each landmark was found (measured ~15 s: proposal ~3 s, registration ~10 s under load).
    The proposal and the fit share one surface index of the target."""
    from faceapp.cli.main import main
    from faceapp.core.correspondence import SurfaceIndex

    built = []
    original = SurfaceIndex.from_mesh.__func__
    monkeypatch.setattr(SurfaceIndex, "from_mesh",
                        classmethod(lambda cls, mesh, **o: built.append(mesh.n_vertices) or original(cls, mesh, **o)))
    out = tmp_path / "walt"
    assert main(["register", str(target_file("walt-head")), "--landmarks", "auto", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    section = report["landmarks"]
    assert section["path"] == "auto"
    assert section["method"] == "mediapipe-face-mesh-views+template-fit"
    assert set(section["sources"]) == set(template.landmark_names)
    assert set(section["sources"].values()) <= {"detector+fit", "fit", "geometry"}
    assert section["sources"]["nose_tip"] == "geometry"
    assert sum(section["source_counts"].values()) == 44
    assert section["flagged"] == [n for n, c in section["confidence"].items() if c < 0.5]
    assert report["registration"]["status"] == "ok"
    assert report["timings_s"]["landmarks"] > 0
    assert (out / "conformed.ply").exists()
    assert len(built) == 1


@pytest.mark.slow
def test_a_head_with_eyes_teeth_and_lashes_is_proposed_on_its_skin(template):
    """ICT's whole head (56 parts): the check fit is done again on the skin, and the landmarks
    come out as good as on the head part alone (measured max 0.67% / 0.69% of face size,
    medians 0.16 / 0.19%; 1.22% max when the check fit keeps the lashes and eye shells)."""
    from faceapp.pipeline.propose import propose_landmarks
    from transfer_cases import ict_head_part, ict_neutral_mesh

    whole, head = ict_neutral_mesh(), ict_head_part()
    true = whole.vertices[template.landmark_ict_vertices]
    size = float(np.linalg.norm(np.ptp(true, axis=0)))
    errors = {}
    for label, mesh in (("whole", whole), ("head", head)):
        proposal = propose_landmarks(mesh, template=template)
        errors[label] = np.linalg.norm(proposal.positions - true, axis=1) / size
        if label == "whole":
            assert any("fitted again to the skin" in line for line in proposal.report)
    assert errors["whole"].max() <= 1.3 * errors["head"].max()
    assert np.median(errors["whole"]) <= 1.3 * np.median(errors["head"])
