"""Fold removal (faceapp.core.folds): a folded mesh comes out fold-free with only the vertices
around the fold moved; a real registration of a sculpted bust (the tight lip-corner roll that
used to leave triangles turned over) ends with none, its fit unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from faceapp.core import metrics
from faceapp.core.folds import folded_triangles, untangle


def _grid(n: int = 15):
    """(v, 3) flat grid with a gentle bump and its (t, 3) triangles."""
    xs, ys = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    v = np.c_[xs.ravel(), ys.ravel(), 0.1 * np.sin(3 * xs.ravel()) * np.cos(2 * ys.ravel())]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def test_a_pushed_vertex_fold_is_removed_locally():
    rest, tri = _grid()
    rotation = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    folded = (rest @ rotation.T) * 40.0 + 5.0                     # any placement and units
    centre = 7 * 15 + 7
    step = 40.0 / 14
    folded[centre] += (np.array([2.5 * step, 0.3 * step, 0.0]) @ rotation.T)   # past its neighbours
    assert metrics.flipped_triangles(rest, folded, tri) > 0
    fixed, info = untangle(folded, rest, tri)
    assert metrics.flipped_triangles(rest, fixed, tri) == 0
    assert info["before"] > 0 and info["after"] == 0
    assert not folded_triangles(rest, fixed, tri).any()
    moved = np.linalg.norm(fixed - folded, axis=1)
    far = np.linalg.norm(rest - rest[centre], axis=1) > 6 / 14   # beyond ~6 rings nothing moves
    assert moved[far].max() == 0.0
    assert moved.max() > 0.5 * step                             # the fold really was pushed open


def test_a_mesh_without_folds_is_returned_unchanged():
    rest, tri = _grid()
    bent = rest + 0.05 * rest[:, [1, 0, 2]]
    fixed, info = untangle(bent, rest, tri)
    np.testing.assert_array_equal(fixed, bent)
    assert info == {"before": 0, "after": 0, "moved": 0, "rounds": 0}


def test_bad_input_is_named():
    rest, tri = _grid()
    with pytest.raises(ValueError, match="differ in shape"):
        untangle(rest[:-1], rest, tri[:10])
    broken = rest.copy()
    broken[3] = np.nan
    with pytest.raises(ValueError):
        untangle(broken, rest, tri)


@pytest.mark.slow
def test_registration_of_a_sculpted_bust_ends_with_no_folds(target_file):
    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template
    from pathlib import Path

    template = load_template()
    mesh = load_mesh(target_file("demosthenes")).mesh
    landmarks = read_landmarks(Path(__file__).parent / "data" / "landmarks" / "demosthenes.json",
                               known_names=template.landmark_names)
    from faceapp.pipeline.register import run_registration

    kept = run_registration(mesh, landmarks, RegistrationOptions(untangle_folds=False), template)
    fixed = run_registration(mesh, landmarks, None, template)
    before = kept.report["registration"]
    after = fixed.report["registration"]
    assert before["flipped_triangles"] > 0          # measured 5 without the fold removal
    assert after["flipped_triangles"] == 0
    assert after["fit_error"]["mean"] == pytest.approx(before["fit_error"]["mean"], abs=2e-4)
    moved = np.linalg.norm(fixed.result.dense - kept.result.dense, axis=1) / after["face_size"]
    assert moved.max() < 0.01 and np.count_nonzero(moved > 1e-9) < 0.05 * len(moved)


def _pushed_deviation(rest, tri, amount=2.5):
    """(v, 3) a deviation that pushes the grid's centre vertex past its neighbours, and that vertex."""
    centre = 7 * 15 + 7
    d = np.zeros_like(rest)
    d[centre] = [amount / 14, 0.3 / 14, 0.0]
    return d, centre


def test_a_shape_that_folds_the_mesh_is_opened_by_a_small_local_change():
    from faceapp.core.folds import area_ratios, unfold_deviations

    rest, tri = _grid()
    folding, centre = _pushed_deviation(rest, tri)
    gentle = 0.02 * np.sin(rest[:, [1, 0, 2]] * 3)                     # folds nothing
    deviations = np.stack([folding, gentle, np.zeros_like(rest)]).astype(np.float32)
    assert (area_ratios(rest, deviations, tri)[0] <= 0).sum() > 0
    fixed, info = unfold_deviations(rest, deviations, tri)
    assert fixed.dtype == np.float32 and fixed.shape == deviations.shape
    assert info["before"][0] > 0 and list(info["before"][1:]) == [0, 0]
    assert list(info["after"]) == [0, 0, 0]
    assert (area_ratios(rest, fixed, tri)[0] > 0).all()
    np.testing.assert_array_equal(fixed[1:], deviations[1:])           # what does not fold is untouched
    change = np.linalg.norm(fixed[0] - deviations[0], axis=1)
    far = np.linalg.norm(rest - rest[centre], axis=1) > 6 / 14
    assert change[far].max() == 0.0 and info["moved"][0] == np.count_nonzero(change > 1e-9)
    # the shape still moves the vertex most of the way
    assert np.linalg.norm(fixed[0, centre]) > 0.5 * np.linalg.norm(deviations[0, centre])


def test_a_fold_the_source_shape_has_itself_is_kept():
    from faceapp.core.folds import area_ratio_lookup, unfold_deviations

    rest, tri = _grid()
    folding, _ = _pushed_deviation(rest, tri)
    turned = np.deg2rad(30)
    source_neutral = rest @ np.array([[np.cos(turned), -np.sin(turned), 0], [np.sin(turned), np.cos(turned), 0],
                                      [0, 0, 1]]).T * 7.0               # another frame and size: ratios do not care
    source = np.stack([folding @ np.array([[np.cos(turned), -np.sin(turned), 0],
                                           [np.sin(turned), np.cos(turned), 0], [0, 0, 1]]).T * 7.0])
    same, info = unfold_deviations(rest, folding[None], tri, area_ratio_lookup(source_neutral, source, tri))
    np.testing.assert_array_equal(same, folding[None])
    assert list(info["before"]) == [0]
    # a source that folds less: only the folds beyond its own are opened
    from faceapp.core.folds import area_ratios

    mild, _ = _pushed_deviation(rest, tri, amount=1.2)
    own = area_ratios(rest, mild[None], tri)[0] <= 0
    assert 0 < own.sum() < (area_ratios(rest, folding[None], tri)[0] <= 0).sum()
    fixed, info = unfold_deviations(rest, folding[None], tri, area_ratio_lookup(rest, mild[None], tri))
    after = area_ratios(rest, fixed, tri)[0] <= 0
    assert info["before"][0] == 1 and info["after"][0] == 0 and not (after & ~own).any()
    with pytest.raises(ValueError, match="reference has 2 shapes"):
        unfold_deviations(rest, folding[None], tri, area_ratio_lookup(rest, np.stack([mild, mild]), tri))
    with pytest.raises(ValueError, match="deviations must have shape"):
        unfold_deviations(rest, folding, tri)


def test_a_fold_that_needs_too_large_a_change_is_left_and_the_others_opened():
    """Two folds in one shape: the deep one would need a vertex moved by more than max_change of
    the shape's largest displacement, so its region is put back; the mild one is opened."""
    from faceapp.core.folds import area_ratios, unfold_deviations

    rest, tri = _grid()
    deep, mild = 3 * 15 + 3, 11 * 15 + 11
    d = np.zeros_like(rest)
    d[deep] = [2.5 / 14, 0.3 / 14, 0.0]
    d[mild] = [1.2 / 14, 0.3 / 14, 0.0]
    near_deep = np.linalg.norm(rest - rest[deep], axis=1) < 6 / 14
    turned = area_ratios(rest, d[None], tri)[0] <= 0
    deep_folds = int((turned & near_deep[tri].all(axis=1)).sum())
    assert deep_folds > 0 and turned.sum() > deep_folds
    opened, info = unfold_deviations(rest, d[None], tri)                # default max_change 0.5: both
    assert info["after"][0] == 0 and not info["kept"][0]
    fixed, info = unfold_deviations(rest, d[None], tri, max_change=0.3)
    change = np.linalg.norm(fixed[0] - d, axis=1)
    assert info["kept"][0] and info["after"][0] == deep_folds
    assert change[near_deep].max() < 1e-12 and change[~near_deep].max() > 1e-3
    assert not ((area_ratios(rest, fixed, tri)[0] <= 0) & ~near_deep[tri].all(axis=1)).any()


@pytest.mark.slow
def test_expressions_on_a_sculpted_head_add_no_folds(target_file):
    """walt-head: the transfer and the mapping turned over some eighty triangles beyond the source
    shapes' own (mouth corners, lids, nostrils); the pipeline's unfolding leaves none, by changes
    small against each shape's motion."""
    from pathlib import Path

    from faceapp.io.landmarks import read_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import transfer_to_target

    template = load_template()
    mesh = load_mesh(target_file("walt-head")).mesh
    landmarks = read_landmarks(Path(__file__).parent / "data" / "landmarks" / "walt-head.json",
                               known_names=template.landmark_names)
    fit = run_registration(mesh, landmarks, None, template).result
    plain = transfer_to_target(mesh, fit.dense, template, face_size=fit.face_size, unfold=False)
    unfolded = transfer_to_target(mesh, fit.dense, template, face_size=fit.face_size)
    folds = unfolded.quality["folds_removed"]
    assert folds["template"]["triangles"] > 5 and folds["target"]["triangles"] > 30       # measured 12, 71
    assert folds["template"]["remaining"] == 0 and folds["target"]["remaining"] == 0
    before = plain.quality["flipped_triangles"]["total"]
    after = unfolded.quality["flipped_triangles"]["total"]
    assert after < 0.5 * before
    change = np.linalg.norm(unfolded.target_deltas - plain.target_deltas, axis=2).max(axis=1) / fit.face_size
    assert change.max() < 0.03 and np.median(change[change > 0]) < 0.005
    assert unfolded.timings_s["unfold"] > 0
