"""Quality checks of transferred expressions (faceapp.core.quality) on known cases."""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core import quality
from faceapp.core.mapping import opening_regions
from faceapp.io.template import load_template


def _grid(n=6):
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    triangles = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return vertices, triangles


def test_flipped_triangles_counts_folds_not_motion():
    vertices, triangles = _grid()
    still = np.zeros_like(vertices)
    lifted = np.zeros_like(vertices)
    lifted[:, 2] = 0.3 * vertices[:, 0]                    # a smooth bend: nothing flips
    fold = np.zeros_like(vertices)
    centre = 14                                             # an inner vertex pushed across its ring
    fold[centre, :2] = [2.5, 2.5]
    counts = quality.flipped_triangles(vertices, np.stack([still, lifted, fold]), triangles)
    assert counts[0] == 0 and counts[1] == 0 and counts[2] > 0
    # the same pass also counts among some triangles: those around the fold, then the others
    around = (triangles == centre).any(axis=1)
    for subset, expected in ((around, counts), (~around, np.zeros(3))):
        total, among = quality.flipped_triangles(vertices, np.stack([still, lifted, fold]), triangles, within=subset)
        np.testing.assert_array_equal(total, counts)
        np.testing.assert_array_equal(among, expected)


def test_checks_of_a_big_target_work_in_bounded_chunks_with_the_same_answers(monkeypatch):
    """A 3M-vertex scan with 120 shapes: the checks take float32 deviations as they are, skip what
    does not move and work a few shapes at a time (they had needed 24 GB and were killed)."""
    vertices, triangles = _grid(12)
    rng = np.random.default_rng(3)
    d = np.zeros((7, len(vertices), 3), np.float32)
    moving = vertices[:, 0] < 5                             # the "face": one side of the grid moves
    d[:, moving] = rng.normal(scale=0.6, size=(7, int(moving.sum()), 3))
    on_face = vertices[:, 0] < 3
    whole = quality.flipped_triangles(vertices, d.astype(np.float64), triangles)
    outside = quality.largest_displacement_outside(d.astype(np.float64), on_face, 2.0)
    assert whole.sum() > 0 and outside.max() > 0
    monkeypatch.setattr(quality, "CHUNK_ROWS", 10)         # one shape at a time
    np.testing.assert_array_equal(quality.flipped_triangles(vertices, d, triangles), whole)
    np.testing.assert_array_equal(quality.flipped_triangles(vertices, d, triangles, moving=moving), whole)
    np.testing.assert_allclose(quality.largest_displacement_outside(d, on_face, 2.0), outside, rtol=1e-6)
    np.testing.assert_allclose(quality.largest_displacement_outside(d, on_face, 2.0, moving), outside, rtol=1e-6)
    np.testing.assert_array_equal(quality.moving_vertices(d, len(vertices)), moving)


def test_flipped_triangles_ignores_slivers():
    vertices, triangles = _grid()
    vertices = np.vstack([vertices, [[2.5, 2.5, 0.0], [2.5000001, 2.5, 0.0], [2.5, 2.5000001, 0.0]]])
    triangles = np.vstack([triangles, [[36, 37, 38]]])     # a sliver with no area to speak of
    jitter = np.zeros_like(vertices)
    jitter[37] = [-1e-6, 1e-6, 0.0]                        # flips the sliver
    assert quality.flipped_triangles(vertices, jitter, triangles)[0] == 0


def test_displacement_outside_the_face():
    d = np.zeros((2, 4, 3))
    d[0, 3] = [0, 0, 2.0]
    d[1, 0] = [5.0, 0, 0]
    on_face = np.array([True, True, False, False])
    assert np.allclose(quality.largest_displacement_outside(d, on_face, 10.0), [0.2, 0.0])


def test_mirror_pairs_and_asymmetry():
    level = load_template().dense
    pairs = quality.mirror_pairs(level.neutral)
    assert (pairs >= 0).mean() > 0.95
    # a symmetric field (x mirrored) has no asymmetry; the mirror of a sided shape matches the
    # other side's shape about as well as the source's own L/R halves do
    left = np.asarray(level.deviation("mouthSmile_L"), dtype=np.float64)
    right = np.asarray(level.deviation("mouthSmile_R"), dtype=np.float64)
    mirror = quality.reflection(np.eye(3))
    symmetric = 0.5 * (left + right[pairs] @ mirror.T)
    assert quality.asymmetry(symmetric, left, pairs, mirror) > 0.1      # symmetric vs one side: not alike
    assert quality.asymmetry(left, right, pairs, mirror) < 0.2           # L and R are mirror images
    assert quality.asymmetry(left, left, pairs, mirror) > 0.5            # one side is not symmetric
    # rotating the frame rotates the mirror with it
    rotation = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    rotated = quality.asymmetry(left @ rotation.T, right @ rotation.T, pairs, quality.reflection(rotation))
    assert rotated == pytest.approx(quality.asymmetry(left, right, pairs, mirror), rel=1e-9)


def test_opening_gap_of_two_strips_and_of_the_template():
    # two strips 0.5 apart across an opening of width 4
    x = np.linspace(0, 4, 9)
    top = np.column_stack([np.repeat(x, 2), np.tile([0.25, 1.0], 9), np.zeros(18)])
    bottom = top * [1, -1, 1]
    vertices = np.vstack([top, bottom])
    tri = []
    for k in range(8):
        a = 2 * k
        tri += [[a, a + 2, a + 3], [a, a + 3, a + 1]]
    tri = np.array(tri)
    triangles = np.vstack([tri, tri[:, ::-1] + 18])          # both facing +Z, as a face does
    up_t = np.arange(len(tri))
    low_t = np.arange(len(tri), 2 * len(tri))
    gap = quality.opening_gap(vertices, triangles, up_t, low_t, corners=[0, 16])
    assert gap == pytest.approx(0.5, rel=0.08)                  # surface samples: slightly over
    # the template: open eyes, a blink nearly closes them, jawOpen opens the mouth
    level = load_template().dense
    v = np.asarray(level.neutral)
    regions = opening_regions(v, level.triangles, level.opening_sides, 0.5)
    side = level.opening_sides["eye_L_upper"]
    args = (level.triangles, regions["eye_L_upper"], regions["eye_L_lower"], [side[0], side[-1]])
    open_gap = quality.opening_gap(v, *args)
    blink = v + np.asarray(level.deviation("eyeBlink_L"))
    assert open_gap > 0.5                                                  # cm: ICT eyes are open
    assert quality.opening_gap(blink, *args, reference=v) < 0.2 * open_gap
    side = level.opening_sides["mouth_upper"]
    margs = (level.triangles, regions["mouth_upper"], regions["mouth_lower"], [side[0], side[-1]])
    jaw = v + np.asarray(level.deviation("jawOpen"))
    assert quality.opening_gap(jaw, *margs, reference=v) > quality.opening_gap(v, *margs) + 1.0
