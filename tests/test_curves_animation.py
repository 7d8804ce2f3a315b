"""Frame evaluation: indirect blending on the target and direct per-frame transfer."""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core.animation import BlendshapeEvaluator, DirectEvaluator, shape_weight_matrix
from faceapp.errors import EmotionSetError
from faceapp.io.emotions import load_emotions
from faceapp.io.template import load_template
from faceapp.pipeline.export import au_combinations, clip_shape_weights
from tools.ict_face import ict_face


@pytest.fixture(scope="module")
def face():
    return ict_face()


def _reference(neutral, deltas, weights):
    return neutral + np.einsum("k,knd->nd", np.asarray(weights, np.float64), deltas)


def test_indirect_frame_is_neutral_plus_weighted_deltas(face):
    mesh, names, deltas = face
    evaluator = BlendshapeEvaluator(mesh.vertices, deltas)
    assert (evaluator.n_shapes, evaluator.n_vertices) == (len(names), mesh.n_vertices)
    rng = np.random.default_rng(1)
    scale = np.abs(mesh.vertices).max()
    for weights in (rng.uniform(0, 1, len(names)),                    # dense: one sgemv
                    np.where(np.arange(len(names)) % 4 == 1, 0.7, 0.0),  # sparse: a weighted sum of a few rows
                    np.zeros(len(names))):
        frame = evaluator.frame(weights)
        assert frame.dtype == np.float32 and frame.shape == mesh.vertices.shape
        assert np.abs(frame - _reference(mesh.vertices, deltas, weights)).max() <= 4e-7 * scale * 8
    assert np.array_equal(evaluator.frame(np.zeros(len(names))), mesh.vertices.astype(np.float32))


@pytest.mark.parametrize("layout", ["static tail", "shuffled"])
def test_vertices_no_shape_moves_keep_the_neutral(face, layout):
    """A head whose back never moves: the evaluator keeps only the moving rows, same result."""
    mesh, names, deltas = face
    rng = np.random.default_rng(7)
    extra = rng.normal(size=(2 * mesh.n_vertices, 3)) * 10
    neutral = np.concatenate([mesh.vertices, extra])
    all_deltas = np.concatenate([deltas, np.zeros((len(names), len(extra), 3))], axis=1)
    if layout == "shuffled":
        order = rng.permutation(len(neutral))
        neutral, all_deltas = neutral[order], all_deltas[:, order]
    evaluator = BlendshapeEvaluator(neutral, all_deltas)
    assert evaluator.n_moving <= mesh.n_vertices < len(neutral)
    scale = np.abs(neutral).max()
    for weights in (rng.uniform(0, 1, len(names)), np.where(np.arange(len(names)) == 3, 0.8, 0.0)):
        frame = evaluator.frame(weights)
        assert np.abs(frame - _reference(neutral, all_deltas, weights)).max() <= 4e-6 * scale
    weights = rng.uniform(0, 1, (4, len(names)))
    many = evaluator.frames(weights)
    for i in range(4):
        assert np.abs(many[i] - evaluator.frame(weights[i])).max() <= 4e-6 * scale
    static = np.flatnonzero(~np.any(all_deltas != 0, axis=(0, 2)))
    assert np.array_equal(many[:, static], np.broadcast_to(neutral[static].astype(np.float32), many[:, static].shape))


def test_sparse_and_dense_paths_agree(face):
    mesh, names, deltas = face
    evaluator = BlendshapeEvaluator(mesh.vertices, deltas)
    weights = np.zeros(len(names))
    weights[[1, 6]] = [0.3, 0.9]
    sparse = evaluator.frame(weights)            # 2 of 10 active: row-sum path (at most a third)
    weights_dense = weights.copy()
    weights_dense[weights_dense == 0] = 1e-30    # all active: sgemv path, same values
    dense = evaluator.frame(weights_dense)
    assert np.abs(sparse - dense).max() < 1e-5


def test_frame_writes_into_out_without_allocating(face):
    mesh, names, deltas = face
    evaluator = BlendshapeEvaluator(mesh.vertices, deltas)
    out = np.empty((mesh.n_vertices, 3), np.float32)
    weights = np.linspace(0, 1, len(names))
    assert evaluator.frame(weights, out=out) is out
    assert np.array_equal(out, evaluator.frame(weights))
    with pytest.raises(ValueError, match="C-contiguous float32"):
        evaluator.frame(weights, out=np.empty((mesh.n_vertices, 3)))
    with pytest.raises(ValueError, match=r"weights must have shape \(k,\) with k = 10"):
        evaluator.frame(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        evaluator.frame(np.full(len(names), np.nan))


def test_many_frames_match_single_frames(face):
    mesh, names, deltas = face
    evaluator = BlendshapeEvaluator(mesh.vertices, deltas)
    weights = np.random.default_rng(2).uniform(0, 1, (7, len(names)))
    frames = evaluator.frames(weights)
    assert frames.shape == (7, mesh.n_vertices, 3)
    for i in range(7):
        assert np.abs(frames[i] - evaluator.frame(weights[i])).max() < 1e-5


def test_evaluator_checks_its_inputs(face):
    mesh, names, deltas = face
    with pytest.raises(ValueError, match=r"deltas must have shape \(k, N, 3\)"):
        BlendshapeEvaluator(mesh.vertices, deltas[0])
    with pytest.raises(ValueError, match="the neutral has"):
        BlendshapeEvaluator(mesh.vertices[:-1], deltas)
    bad = deltas.copy()
    bad[0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        BlendshapeEvaluator(mesh.vertices, bad)


@pytest.fixture(scope="module")
def linear_case():
    """Source: the template's coarse level and its 55 deviations. Target: its dense level,
    stretched, rotated and scaled (another face in other units). The frame transfer is
    linear: the subdivision stencil, then the same 3x3 map."""
    template = load_template()
    source_deltas = template.coarse.deviations.astype(np.float64)
    rotation = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    linear = 25.0 * rotation @ np.diag([1.3, 0.8, 1.1])
    target_neutral = (template.upsample @ template.coarse.neutral) @ linear.T + [100.0, -40.0, 7.0]
    upsample = template.upsample

    def frame_transfer(source_frame):
        return (upsample @ np.asarray(source_frame, np.float64)) @ linear.T

    return template, source_deltas, target_neutral, frame_transfer


def test_direct_and_indirect_modes_agree_for_a_linear_transfer(linear_case):
    template, source_deltas, target_neutral, frame_transfer = linear_case
    target_deltas = np.stack([frame_transfer(d) for d in source_deltas])
    indirect = BlendshapeEvaluator(target_neutral, target_deltas)
    direct = DirectEvaluator(target_neutral, source_deltas, frame_transfer)
    clip = load_emotions()["fear"]
    _, weights = clip_shape_weights(clip, template.coarse.shape_names)
    size = np.ptp(target_neutral, axis=0).max()
    motion = np.abs(target_deltas).max()
    assert motion > 0.01 * size
    a, b = indirect.frames(weights), direct.frames(weights)
    assert a.shape == b.shape == (clip.frames, len(target_neutral), 3)
    assert np.abs(a - b).max() <= 2e-6 * size
    assert np.abs(a[10] - target_neutral).max() > 0.01 * motion  # the frames really move


def test_direct_mode_differs_for_a_nonlinear_transfer(linear_case):
    template, source_deltas, target_neutral, frame_transfer = linear_case

    def bent(source_frame):
        moved = frame_transfer(source_frame)
        return moved + 0.5 * moved ** 2 / np.abs(moved).max().clip(1e-12)

    target_deltas = np.stack([bent(d) for d in source_deltas])
    weights = clip_shape_weights(load_emotions()["fear"], template.coarse.shape_names)[1]
    a = BlendshapeEvaluator(target_neutral, target_deltas).frames(weights)
    b = DirectEvaluator(target_neutral, source_deltas, bent).frames(weights)
    assert np.abs(a - b).max() > 1e-3 * np.abs(target_deltas).max()


def test_direct_mode_checks_the_transfer_result(linear_case):
    template, source_deltas, target_neutral, _ = linear_case
    direct = DirectEvaluator(target_neutral, source_deltas, lambda d: np.zeros((5, 3)))
    with pytest.raises(ValueError, match="frame_transfer returned shape"):
        direct.frame(np.zeros(len(source_deltas)))
    with pytest.raises(TypeError, match="callable"):
        DirectEvaluator(target_neutral, source_deltas, None)


def test_au_keys_map_to_source_shapes_through_the_template_table():
    template = load_template()
    names = template.coarse.shape_names
    combinations = au_combinations(template)
    matrix = shape_weight_matrix(("AU12", "AU27", "jawOpen"), names, combinations)
    assert matrix.shape == (3, len(names))
    assert matrix[0, names.index("mouthSmile_L")] == 1.0 and matrix[0, names.index("mouthSmile_R")] == 1.0
    assert matrix[0].sum() == 2.0
    assert matrix[1, names.index("jawOpen")] == 1.0 and matrix[2, names.index("jawOpen")] == 1.0
    # an AU's deviation on the template equals its shapes' weighted sum
    assert np.allclose(matrix[0] @ template.coarse.deviations.reshape(len(names), -1),
                       template.au_deviation("coarse", "AU12").ravel(), atol=1e-6)
    with pytest.raises(EmotionSetError, match="AU99 is neither a shape of the target nor a known AU"):
        shape_weight_matrix(("AU99",), names, combinations)
    with pytest.raises(EmotionSetError, match="uses the shape mouthSmile_L, which the target has no deltas for"):
        shape_weight_matrix(("AU12",), ("jawOpen",), combinations)
