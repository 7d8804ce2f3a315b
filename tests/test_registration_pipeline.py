"""The registration pipeline and ``faceapp register``: ground-truth accuracy, bad input, the report."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from faceapp.core import metrics
from faceapp.core.landmarks import LandmarkSet
from faceapp.core.mesh import Mesh
from faceapp.errors import RegistrationError
from faceapp.pipeline.register import run_registration

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import ground_truth  # noqa: E402

# generous bounds over what benchmarks/registration.py measures on these cases (see its table)
MESH_P95 = 0.03
CLOUD_P95 = 0.035
HARD_P95 = 0.055        # face B: its rim slides most (benchmark: ~3.4-4%)


@pytest.fixture(scope="module")
def template():
    from faceapp.io.template import load_template

    return load_template()


def _landmarks(template, positions):
    return LandmarkSet(template.landmark_names, positions)


@pytest.fixture(scope="module")
def small_case(template):
    return ground_truth.make_case("remesh5k_A", template)


@pytest.mark.slow
def test_remeshed_ground_truth_face_is_accurate_with_no_flips(template, small_case):
    reg = run_registration(small_case.mesh, _landmarks(template, small_case.landmarks), template=template)
    corr = metrics.correspondence_errors(reg.result.dense, small_case.true_positions["dense"]) / small_case.face_size
    assert np.percentile(corr, 95) < MESH_P95
    r = reg.report["registration"]
    assert r["status"] == "ok" and r["failure"] is None and not r["warnings"]
    assert r["fit_error"]["mean"] < 0.003
    # the true positions of this face fold no triangle (some ICT identities fold one at a mouth corner)
    assert metrics.flipped_triangles(template.dense.neutral, small_case.true_positions["dense"],
                                     template.dense.triangles) == 0
    assert r["flipped_triangles"] == 0
    assert r["landmark_residuals"]["max"] < 0.02
    assert r["deformation"]["p95"] < 0.1


@pytest.mark.slow
def test_other_units_and_orientation_give_the_same_accuracy(template):
    case = ground_truth.make_case("scale0.01_B_rot", template)
    reg = run_registration(case.mesh, _landmarks(template, case.landmarks), template=template)
    corr = metrics.correspondence_errors(reg.result.dense, case.true_positions["dense"]) / case.face_size
    assert np.percentile(corr, 95) < HARD_P95
    assert reg.report["registration"]["status"] == "ok"


@pytest.mark.slow
def test_noisy_point_cloud_target_registers(template):
    case = ground_truth.make_case("points_A", template)
    reg = run_registration(case.mesh, _landmarks(template, case.landmarks), template=template)
    corr = metrics.correspondence_errors(reg.result.dense, case.true_positions["dense"]) / case.face_size
    assert np.percentile(corr, 95) < CLOUD_P95
    assert reg.report["target"]["kind"] == "points"
    assert reg.report["registration"]["status"] == "ok"
    assert reg.report["registration"]["flipped_triangles"] == 0


# ---------------------------------------------------------------------- bad input
def test_missing_landmarks_are_named(template, small_case):
    keep = [n for n in template.landmark_names if n not in ("nose_tip", "chin")]
    lm = LandmarkSet(tuple(keep), small_case.landmarks[[template.landmark_names.index(n) for n in keep]])
    with pytest.raises(RegistrationError, match=r"2 of the 44 landmarks are missing: nose_tip, chin"):
        run_registration(small_case.mesh, lm, template=template)


def test_coincident_landmarks_are_refused(template, small_case):
    positions = small_case.landmarks.copy()
    positions[template.landmark_names.index("chin")] = positions[template.landmark_names.index("nose_tip")]
    with pytest.raises(RegistrationError, match="same place: nose_tip = chin"):
        run_registration(small_case.mesh, _landmarks(template, positions), template=template)


def test_collinear_landmarks_are_refused(template, small_case):
    t = np.linspace(0, 1, len(template.landmark_names))[:, None]
    positions = small_case.landmarks[0] + t * [10.0, 1.0, 0.5]
    with pytest.raises(RegistrationError, match="one line"):
        run_registration(small_case.mesh, _landmarks(template, positions), template=template)


def test_landmarks_far_off_the_surface_are_named(template, small_case):
    positions = small_case.landmarks.copy()
    k = template.landmark_names.index("eye_outer_L")
    positions[k] += [0.0, 0.0, 0.3 * small_case.face_size]
    with pytest.raises(RegistrationError, match=r"far off the target surface.*eye_outer_L"):
        run_registration(small_case.mesh, _landmarks(template, positions), template=template)


def test_target_far_smaller_than_its_landmarks(template, small_case):
    tiny = small_case.mesh.with_vertices(small_case.mesh.vertices * 0.01)
    with pytest.raises(RegistrationError, match="far smaller than its landmarks"):
        run_registration(tiny, _landmarks(template, small_case.landmarks), template=template)


@pytest.mark.slow
def test_a_target_that_is_not_a_face_is_flagged_failed(template, small_case):
    import trimesh

    # a sphere of the face's size with the face's landmarks projected onto it
    centre = small_case.landmarks.mean(axis=0)
    radius = 0.6 * small_case.face_size
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    vertices = sphere.vertices + centre
    directions = small_case.landmarks - centre
    on_sphere = centre + radius * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    reg = run_registration(Mesh.from_triangles(vertices, sphere.faces), _landmarks(template, on_sphere),
                           template=template)
    r = reg.report["registration"]
    assert r["status"] == "failed", r
    assert r["failure"]


# ---------------------------------------------------------------------- the command
@pytest.mark.slow
def test_cli_writes_the_conformed_template_and_the_report(template, small_case, tmp_path, capsys):
    from faceapp.cli.main import main
    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import load_mesh, save_mesh

    target = tmp_path / "face.ply"
    save_mesh(small_case.mesh, target)
    lm = write_landmarks(tmp_path / "lm.json", _landmarks(template, small_case.landmarks))
    out = tmp_path / "out"
    assert main(["register", str(target), "--landmarks", str(lm), "--out", str(out), "--log"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert any(line.startswith("coarse") for line in printed) and any(line.startswith("dense") for line in printed)
    report = json.loads((out / "report.json").read_text())
    assert {"path", "kind", "vertices", "faces"} <= set(report["target"])
    assert report["target"]["vertices"] == small_case.mesh.n_vertices
    r = report["registration"]
    assert {"coarse_vertices", "dense_vertices", "iterations", "fit_error", "flipped_triangles", "status",
            "warnings"} <= set(r)
    assert set(r["fit_error"]) == {"mean", "p95", "max"}
    assert r["dense_vertices"] == template.dense.n_vertices
    # the ground-truth face has open eyes and mouth: the report and the summary say they were matched
    assert sorted(r["matched_openings"]) == ["eye_L", "eye_R", "mouth"]
    assert any(line.startswith("openings matched onto the target's holes:") for line in printed)
    assert {"load", "rigid", "nonrigid_coarse", "nonrigid_dense", "total"} <= set(report["timings_s"])
    conformed = load_mesh(out / "conformed.ply").mesh
    neutral = load_mesh(out / "template_neutral.ply").mesh
    assert conformed.n_vertices == neutral.n_vertices == template.dense.n_vertices
    np.testing.assert_array_equal(conformed.triangles, neutral.triangles)
    np.testing.assert_allclose(neutral.vertices, template.dense.neutral, atol=1e-5)
    errors = np.load(out / "fit_error.npy")
    assert errors.shape == (template.dense.n_vertices,)
    corr = metrics.correspondence_errors(conformed.vertices, small_case.true_positions["dense"])
    assert np.percentile(corr, 95) / small_case.face_size < MESH_P95


def test_cli_refuses_a_landmark_file_with_missing_landmarks(template, small_case, tmp_path, capsys):
    from faceapp.cli.main import main
    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import save_mesh

    target = tmp_path / "face.ply"
    save_mesh(small_case.mesh, target)
    names = template.landmark_names[:40]
    lm = write_landmarks(tmp_path / "lm.json", LandmarkSet(names, small_case.landmarks[:40]))
    assert main(["register", str(target), "--landmarks", str(lm), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "4 of the 44 landmarks are missing" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "report.json").exists()


@pytest.mark.slow
def test_an_unsure_head_coverage_fits_head_and_mask_and_keeps_the_closer(template, shared_data):
    """A stylised head (the ogre brucewick) is between a full head and a face-only scan: both fits
    run and the one closer to the target is kept; with the threshold alone it is the head's."""
    from dataclasses import replace

    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(next((shared_data / "targets" / "brucewick").glob("*.obj"))).mesh
    landmarks = read_landmarks(Path(__file__).parent / "data" / "landmarks" / "brucewick.json",
                               known_names=template.landmark_names)
    options = RegistrationOptions()
    low, high = options.head_unsure
    report = run_registration(mesh, landmarks, options, template).report["registration"]
    assert low <= report["head_coverage"] < high
    choice = report["head_choice"]
    assert set(choice) == {"head", "face"} and choice["head"] != choice["face"]
    assert report["fit_error"]["mean"] == pytest.approx(min(choice.values()), rel=1e-9)
    assert report["head_vertices"] == (template.head.n_vertices if choice["head"] < choice["face"] else 0)
    alone = run_registration(mesh, landmarks, replace(options, head_unsure=None), template).report["registration"]
    assert alone["head_choice"] is None and alone["head_vertices"] == template.head.n_vertices
    assert alone["fit_error"]["mean"] == pytest.approx(choice["head"], rel=1e-9)


def test_head_unsure_is_validated():
    from faceapp.core.nonrigid import RegistrationOptions

    for bad in ((0.5, 0.1), (-0.1, 0.5), (0.2, 1.5)):
        with pytest.raises(ValueError, match="head_unsure"):
            RegistrationOptions(head_unsure=bad)
    assert RegistrationOptions(head_unsure=None).head_unsure is None


@pytest.mark.slow
def test_a_rounding_level_change_of_the_target_does_not_change_the_fit(template, shared_data):
    """The fit is a continuous function of its input: the scan demosthenes moved by 1e-9 of its
    size gives the same conformed template. (With the closest triangle's plane as the data
    target, which jumps where the closest point crosses an edge, such a change moved vertices by
    several % of face size and the mean fit error from 0.27 to 0.34%.)"""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(next((shared_data / "targets" / "demosthenes").glob("*.obj"))).mesh
    landmarks = read_landmarks(Path(__file__).parent / "data" / "landmarks" / "demosthenes.json",
                               known_names=template.landmark_names)
    size = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    nudge = np.random.default_rng(0).normal(scale=1e-9 * size, size=mesh.vertices.shape)
    nudged = dataclasses.replace(mesh, vertices=mesh.vertices + nudge)
    first = run_registration(mesh, landmarks, None, template).result
    second = run_registration(nudged, landmarks, None, template).result
    moved = np.linalg.norm(first.dense - second.dense, axis=1).max() / first.face_size
    assert moved < 1e-6


@pytest.mark.slow
def test_a_bust_chest_far_below_the_face_is_no_target_to_template_error(template, shared_data):
    """demosthenes is a bust: its chest lies up to 1.3 face sizes below the face. Chest points are
    nearest to interior edges of the template's bearded underside (a ridge seen from afar), not
    to its rim, so the boundary test alone counted them: a target-to-template mean of 12.7% of
    face size for a good fit. Only target points within the registration's reach count."""
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(next((shared_data / "targets" / "demosthenes").glob("*.obj"))).mesh
    landmarks = read_landmarks(Path(__file__).parent / "data" / "landmarks" / "demosthenes.json",
                               known_names=template.landmark_names)
    reg = run_registration(mesh, landmarks, None, template)
    size = reg.result.face_size
    reverse = reg.report["registration"]["fit_error_target_to_template"]
    assert reverse["mean"] < 0.005 and reverse["p95"] < 0.02
    assert reg.target_errors.shape == reg.target_covered.shape == (mesh.n_vertices,)
    reach = reg.report["registration"]["options"]["max_distance"] * size
    assert reg.target_errors[reg.target_covered].max() <= reach
    # what the boundary test alone counts: the chest points, far off
    errors, interior = metrics.target_to_template_errors(mesh.vertices, reg.result.dense, template.dense.triangles)
    assert np.count_nonzero(interior & (errors > 0.5 * size)) > 100
    assert np.array_equal(reg.target_covered, interior & (errors <= reach))


@pytest.mark.slow
def test_a_head_with_eyes_teeth_and_lashes_is_fitted_to_its_skin(template):
    """ICT's whole head (56 parts: eyeballs, teeth, gums, tongue, lashes, the shells over the
    eyes) with its exact landmarks: the fit is refitted to the skin alone and lands where the
    head part alone does (measured p95 0.146% / 0.143% of face size; the first pass, pulled
    by the lashes and shells at the lids, 0.78%)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from transfer_cases import ict_head_part, ict_neutral_mesh

    whole, head = ict_neutral_mesh(), ict_head_part()
    landmarks = LandmarkSet(tuple(template.landmark_names), whole.vertices[template.landmark_ict_vertices])
    size = float(np.linalg.norm(np.ptp(landmarks.positions, axis=0)))
    truth = np.asarray(template.dense.neutral)
    fits, marked = {}, {"whole": set(), "head": set()}
    for label, mesh in (("whole", whole), ("head", head)):
        registration = run_registration(mesh, landmarks, template=template, on_step=lambda s: marked[label].add(s.fit))
        errors = metrics.correspondence_errors(registration.result.dense, truth) / size
        fits[label] = (float(np.percentile(errors, 95)), registration.report)
    left_out = fits["whole"][1]["registration"]["parts_left_out"]
    assert left_out["parts"] >= 40 and left_out["vertices"] >= 12000     # the eyeballs alone have 3140
    assert fits["head"][1]["registration"]["parts_left_out"] is None         # one part: one fit
    assert fits["whole"][1]["timings_s"]["first_pass"] > 0
    assert marked == {"whole": {None, (1, 2, "skin")}, "head": {None}}     # observers see the second fit as such
    assert fits["whole"][0] <= 1.1 * fits["head"][0] + 1e-4 and fits["whole"][0] < 0.003
