"""A face that is not neutral: its expression read off the landmarks, the template posed like it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from faceapp.core import metrics
from faceapp.core.expression_rest import (MAX_RESIDUAL_RATIO, estimate_rest_expression, posed_template, rest_template,
                                          weighted_shapes)
from faceapp.core.landmarks import LandmarkSet
from faceapp.core.rigid import Similarity
from faceapp.io.landmarks import write_landmarks
from faceapp.io.meshes import save_mesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import ground_truth  # noqa: E402


def _moved(points, seed: int):
    """``points`` under a random similarity (other units, pose and place)."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.linalg.det(q))
    return Similarity(rng.uniform(0.1, 10.0), rotation, rng.normal(size=3) * 50).apply(points)


def test_the_template_posed_with_its_own_shapes_is_read_back(template):
    coarse = template.coarse
    weights = {"jawOpen": 0.4, "mouthSmile_L": 0.3, "mouthSmile_R": 0.3}
    landmarks = _moved(coarse.landmark_positions(np.asarray(coarse.neutral) + weighted_shapes(coarse, weights)), 1)
    rest = estimate_rest_expression(coarse, landmarks)
    assert rest.applied and rest.residual_ratio < 0.3
    # damped: the jaw shares what the landmarks see of it with the lip funnel
    assert 0.25 <= rest.weights["jawOpen"] <= 0.4 and rest.weights.get("mouthFunnel", 0) <= 0.25, rest.weights
    for shape in ("mouthSmile_L", "mouthSmile_R"):
        assert abs(rest.weights[shape] - weights[shape]) < 0.06, rest.weights
    assert not {"eyeBlink_L", "eyeBlink_R", "mouthPucker"} & set(rest.weights)
    # the neutral template's own landmarks: nothing to explain
    neutral = estimate_rest_expression(coarse, _moved(coarse.landmark_positions(), 2))
    assert not neutral.applied and neutral.weights == {}


@pytest.mark.parametrize("case_name", ["remesh20k_B", "scale100_D_zup", "stretch_x_E", "heldout3_8k_rot"])
def test_a_neutral_face_of_its_own_shape_is_fitted_from_the_neutral_template(template, case_name):
    """An identity's own shape reads as a trace of a smile or a pucker (weights up to 0.8 on a
    stretched face); it explains too little of the landmarks' departure to be used."""
    case = ground_truth.make_case(case_name, template)
    rest = estimate_rest_expression(template.coarse, case.landmarks)
    assert not rest.applied and rest.residual_ratio > MAX_RESIDUAL_RATIO
    assert rest_template(template, rest) is template


def test_the_posed_template_moves_every_level_and_keeps_the_input(template):
    weights = {"jawOpen": 0.5}
    posed = posed_template(template, weights)
    for name in ("coarse", "dense"):
        level, moved = getattr(template, name), getattr(posed, name)
        np.testing.assert_allclose(moved.neutral - level.neutral, 0.5 * np.asarray(level.deviation("jawOpen")),
                                   atol=1e-6)
    # the head level (no shapes) carries the coarse level's motion where the two overlap
    carried = template.head_to_coarse @ (posed.head.neutral - template.head.neutral)
    wanted = posed.coarse.neutral - template.coarse.neutral
    assert np.linalg.norm(carried - wanted, axis=1).max() < 0.15 * np.linalg.norm(wanted, axis=1).max()
    assert np.abs(posed.head.neutral - template.head.neutral).max() > 0.5
    assert posed_template(template, {}) is template
    assert template.coarse.neutral is not posed.coarse.neutral


@pytest.mark.slow
def test_faceapp_register_fits_a_face_with_its_jaw_open(template, tmp_path, capsys):
    """A face whose jaw is turned 10 degrees open (a rotation about the jaw joint, which no
    weighting of the template's shapes reproduces), in other units and pose: ``faceapp
    register`` says the face is not neutral, and its correspondence is far closer to the truth
    than the fit from the neutral template (``--neutral-rest``)."""
    from faceapp.cli.main import main

    case = ground_truth.make_case("posed1_jaw10_rot", template)
    target = tmp_path / "open.ply"
    save_mesh(case.mesh, target)
    lm = write_landmarks(tmp_path / "lm.json", LandmarkSet(template.landmark_names, case.landmarks))
    p95 = {}
    for label, extra in (("posed", []), ("neutral", ["--neutral-rest"])):
        out = tmp_path / label
        assert main(["register", str(target), "--landmarks", str(lm), "--out", str(out), *extra]) == 0
        printed = capsys.readouterr().out
        report = json.loads((out / "report.json").read_text())["registration"]
        from faceapp.io.meshes import load_mesh

        conformed = load_mesh(out / "conformed.ply").mesh.vertices
        p95[label] = np.percentile(metrics.correspondence_errors(conformed, case.true_positions["dense"]), 95)
        if label == "posed":
            rest = report["rest_expression"]
            assert rest["applied"] and rest["weights"]["jawOpen"] > 0.15 and rest["residual_ratio"] < 0.6
            assert "the face is not neutral: fitted from the template posed like it (jawOpen" in printed
            assert report["flipped_triangles"] <= 5
        else:
            assert report["rest_expression"] is None and "not neutral" not in printed
    assert p95["posed"] < 0.75 * p95["neutral"], p95
    # the whole job says it too, and --neutral-rest reaches its registration
    assert main(["run", str(target), "--landmarks", str(lm), "--out", str(tmp_path / "job"), "--export", "curves"]) == 0
    assert "the face is not neutral" in capsys.readouterr().out
    assert main(["run", str(target), "--landmarks", str(lm), "--out", str(tmp_path / "job2"), "--export", "curves",
                 "--neutral-rest"]) == 0
    assert "not neutral" not in capsys.readouterr().out
    report = json.loads((tmp_path / "job2" / "report.json").read_text())
    assert report["registration"]["rest_expression"] is None


@pytest.mark.slow
def test_expressions_go_onto_the_faces_own_pose(template):
    """On a face with its jaw turned 8 degrees open (ICT's topology, so every vertex's true
    expression is known: ICT adds its shapes to any face), the shapes transferred from the
    template posed like the face are far closer to the truth than from the neutral template."""
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import transfer_to_target

    face = ground_truth.posed(ground_truth.face("H1").vertices, {"jaw": 8.0})
    mesh = ground_truth._head_mesh(face)
    landmarks = LandmarkSet(template.landmark_names, face[np.asarray(template.landmark_ict_vertices)])
    registration = run_registration(mesh, landmarks, template=template)
    rest = registration.result.rest_expression
    assert rest.applied
    shapes = ("jawOpen", "mouthSmile_L", "mouthFunnel", "eyeBlink_R", "browInnerUp_L")
    truth = np.stack([ground_truth.ict_expression(s)[:mesh.n_vertices] for s in shapes])
    error = {}
    for label, given in (("posed", rest), ("neutral", None)):
        result = transfer_to_target(mesh, registration.result.dense, template, face_size=registration.result.face_size,
                                    quality=False, aus=False, rest=given)
        moved = np.stack([result.delta(s) for s in shapes])
        face_vertices = result.movement.on_face
        error[label] = float(np.linalg.norm(moved - truth, axis=2)[:, face_vertices].mean())
    assert error["posed"] < 0.8 * error["neutral"], error
