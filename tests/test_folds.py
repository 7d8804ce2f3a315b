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
