"""Deviation transfer (faceapp.core.transfer) with perfect correspondence on ICT faces.

The conformed target of an ICT identity is exactly the template evaluated on that identity,
and the model's expressions add to any identity, so the true target deviation of every shape
is the source deviation itself (and ``A delta`` on a face stretched by ``A``).
"""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core.transfer import (METHODS, Transfer, TransferOptions, directed_edges, prepare_transfer,
                                   transfer_deviations)
from transfer_cases import ict_case, relative_errors

SHAPES = ("jawOpen", "eyeBlink_L", "mouthSmile_R", "browInnerUp_L", "cheekPuff_L", "mouthFunnel")


@pytest.fixture(scope="module")
def case():
    return ict_case(SHAPES, identities=3)


def _rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


@pytest.mark.parametrize("method", METHODS)
def test_neutral_in_gives_neutral_out_exactly(case, method):
    # a differently shaped, rotated, scaled and moved target: zero deviations stay zero
    target = case.identity_neutral(0) @ _rotation([1, 2, 0.5], 35).T * 12.5 + [3.0, -40.0, 7.0]
    transfer = prepare_transfer(method, case.neutral, target, case.triangles, case.rim)
    out = transfer.apply(np.zeros((2, case.n, 3)))
    assert out.shape == (2, case.n, 3)
    assert np.abs(out).max() <= 1e-12 * np.abs(target).max()


@pytest.mark.parametrize("method", METHODS)
def test_self_transfer_keeps_scale_and_frame(case, method):
    # target = the source rotated, scaled by 10 and moved: the expressions follow exactly (copy,
    # localmap) or closely (the gradient methods cannot reproduce a 1-ring exactly)
    rot = _rotation([0.3, -1, 0.2], 70)
    target = case.neutral @ rot.T * 10.0 + [5.0, 1.0, -2.0]
    out = transfer_deviations(method, case.neutral, target, case.triangles, case.rim, case.deviations)
    truth = case.deviations @ (10.0 * rot).T
    rel, p95, _ = relative_errors(out, truth)
    bound = {"copy": 1e-9, "localmap": 1e-9, "paper": 0.25, "sumner": 0.25}[method]
    assert rel.mean() <= bound, rel


def test_localmap_is_equivariant_under_affine_maps(case):
    # the expressions of an affine image of the source are the same affine image of its
    # expressions, for every vertex and every shape (integrated or not)
    linear = np.array([[1.3, 0.2, 0.0], [-0.1, 0.8, 0.15], [0.05, 0.0, 1.15]]) * 3.0
    target = case.neutral @ linear.T + [1.0, 2.0, 3.0]
    truth = case.deviations @ linear.T
    for integrate in (False, True):
        options = TransferOptions(localmap_integrate=integrate)
        out = prepare_transfer("localmap", case.neutral, target, case.triangles, case.rim, options).apply(case.deviations)
        error = np.linalg.norm(out - truth, axis=2).max()
        assert error <= 1e-8 * np.linalg.norm(truth, axis=2).max(), (integrate, error)
    # plain copying cannot do this: it only removes a similarity
    copied = transfer_deviations("copy", case.neutral, target, case.triangles, case.rim, case.deviations)
    assert relative_errors(copied, truth)[0].mean() > 0.05


@pytest.mark.parametrize("method", METHODS)
def test_results_do_not_depend_on_units(case, method):
    target = case.identity_neutral(1)
    small = transfer_deviations(method, case.neutral, target, case.triangles, case.rim, case.deviations)
    # the same faces in millimetres (source and target): the deviations are 10x, nothing else
    large = transfer_deviations(method, case.neutral * 10, target * 10, case.triangles, case.rim,
                                case.deviations * 10)
    assert np.allclose(large, small * 10, atol=1e-9 * np.abs(large).max())


# generous bounds from benchmarks/transfer.py (perfect correspondence): mean relative error over
# the shapes on identity targets and on stretched ones
ERROR_BOUNDS = {
    "copy": (0.10, 0.30),
    "localmap": (0.15, 0.15),
    "paper": (0.30, 0.50),
    "sumner": (0.30, 0.50),
}


@pytest.mark.parametrize("method", METHODS)
def test_perfect_correspondence_error_bounds(case, method):
    stretch = np.diag([1.25, 0.85, 1.1])
    rel_identity, rel_stretched = [], []
    for k in range(case.n_identities):
        target = case.identity_neutral(k)
        out = transfer_deviations(method, case.neutral, target, case.triangles, case.rim, case.deviations)
        rel_identity.append(relative_errors(out, case.deviations)[0].mean())
        out = transfer_deviations(method, case.neutral, target @ stretch.T, case.triangles, case.rim,
                                  case.deviations)
        rel_stretched.append(relative_errors(out, case.deviations @ stretch.T)[0].mean())
    bound_identity, bound_stretched = ERROR_BOUNDS[method]
    assert np.mean(rel_identity) <= bound_identity, rel_identity
    assert np.mean(rel_stretched) <= bound_stretched, rel_stretched
    # every method actually moves the face (a face left still scores 1.0)
    assert max(rel_identity) < 0.5


@pytest.mark.parametrize("method", ["paper", "sumner", "localmap"])
def test_factored_once_and_batches_agree(case, method):
    options = TransferOptions(localmap_integrate=True) if method == "localmap" else None
    transfer = prepare_transfer(method, case.neutral, case.identity_neutral(2), case.triangles, case.rim, options)
    assert isinstance(transfer, Transfer)
    all_at_once = transfer.apply(case.deviations)
    one = transfer.apply(case.deviations[3])
    assert one.shape == (case.n, 3)
    assert np.allclose(one, all_at_once[3], atol=1e-12)
    assert np.allclose(transfer.apply(case.deviations[:2]), all_at_once[:2], atol=1e-12)


def test_rim_anchor_still_pins_the_rim(case):
    target = case.identity_neutral(0)
    jaw = case.deviations[list(case.shape_names).index("jawOpen")]
    rim = case.rim
    for method in ("paper", "sumner"):
        still = prepare_transfer(method, case.neutral, target, case.triangles, rim,
                                 TransferOptions(rim_anchor="still", rim_weight=1e4)).apply(jaw)
        assert np.linalg.norm(still[rim], axis=1).max() <= 0.01 * np.linalg.norm(jaw, axis=1).max()
        follows = prepare_transfer(method, case.neutral, target, case.triangles, rim).apply(jaw)
        assert np.linalg.norm(follows[rim], axis=1).max() > 0.05 * np.linalg.norm(jaw, axis=1).max()


def test_bad_input_is_refused(case):
    with pytest.raises(ValueError, match="unknown transfer method"):
        prepare_transfer("magic", case.neutral, case.neutral, case.triangles, case.rim)
    with pytest.raises(ValueError, match="same shape"):
        prepare_transfer("copy", case.neutral, case.neutral[:-1], case.triangles, case.rim)
    with pytest.raises(ValueError, match="rim"):
        prepare_transfer("paper", case.neutral, case.neutral, case.triangles, [])
    with pytest.raises(ValueError, match="rim_weight"):
        TransferOptions(rim_weight=0)
    transfer = prepare_transfer("copy", case.neutral, case.neutral, case.triangles, case.rim)
    with pytest.raises(ValueError, match="source_deviations"):
        transfer.apply(np.zeros((2, case.n - 1, 3)))
    bad = np.zeros((case.n, 3))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        transfer.apply(bad)


def test_directed_edges_are_the_one_rings():
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    edges = directed_edges(triangles, 4)
    pairs = {tuple(e) for e in edges}
    assert pairs == {(0, 1), (1, 0), (1, 2), (2, 1), (0, 2), (2, 0), (2, 3), (3, 2), (0, 3), (3, 0)}


@pytest.mark.parametrize("method", METHODS)
def test_absolute_expression_scale_keeps_the_physical_size(case, method):
    # a face 20% smaller than the source, in mm (source cm): "face" scales the expressions with
    # the face (0.8 * 10), the absolute scale keeps the source's size in the target's units (10)
    rot = _rotation([0.2, 1, -0.4], 25)
    target = case.neutral @ (8.0 * rot).T + [1.0, 2.0, 3.0]
    face = transfer_deviations(method, case.neutral, target, case.triangles, case.rim, case.deviations)
    absolute = prepare_transfer(method, case.neutral, target, case.triangles, case.rim, expression_scale=10.0)
    assert absolute.deviation_scale == 10.0
    assert prepare_transfer(method, case.neutral, target, case.triangles, case.rim).deviation_scale == \
        pytest.approx(8.0)
    out = absolute.apply(case.deviations)
    bound = {"copy": 1e-9, "localmap": 1e-9, "paper": 0.25, "sumner": 0.25}[method]
    assert relative_errors(out, case.deviations @ (10.0 * rot).T)[0].mean() <= bound
    # the two differ by the face's scale only (exactly for the linear methods)
    if method in ("copy", "localmap"):
        assert np.abs(out - face * (10.0 / 8.0)).max() <= 1e-9 * np.abs(out).max()
    assert np.abs(absolute.apply(np.zeros((1, case.n, 3)))).max() == 0.0
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError):
            prepare_transfer(method, case.neutral, target, case.triangles, case.rim, expression_scale=bad)
