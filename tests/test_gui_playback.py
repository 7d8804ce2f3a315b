"""The playback proxy: a vertex subset of the target drawn while the timeline moves fast
(faceapp.session.timeline.playback_proxy), and the Animator's proxy frames (no window needed)."""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.gui.timeline import Animator
from faceapp.session.timeline import PROXY_TRIANGLES, PlaybackProxy, playback_proxy


@pytest.fixture(scope="module")
def walt(target_file):
    from faceapp.pipeline.target import load_target

    return load_target(target_file("walt-head")).mesh


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_proxy_is_a_subset_covering_the_surface(walt):
    proxy = playback_proxy(walt.vertices, walt.triangles, max_triangles=3000)
    assert isinstance(proxy, PlaybackProxy)
    index, triangles = proxy.vertex_index, proxy.triangles
    assert np.all(np.diff(index) > 0) and index[0] >= 0 and index[-1] < walt.n_vertices
    assert triangles.shape[1] == 3 and 0.5 * 3000 <= len(triangles) <= 3000
    assert triangles.min() == 0 and triangles.max() == proxy.n_vertices - 1
    assert np.all((triangles[:, 0] != triangles[:, 1]) & (triangles[:, 1] != triangles[:, 2])
                  & (triangles[:, 0] != triangles[:, 2]))
    np.testing.assert_array_equal(proxy.restrict(walt.vertices), walt.vertices[index])
    # every target vertex (of a triangle) is near a proxy vertex: relative to the head's size
    from scipy.spatial import cKDTree

    used = np.unique(walt.triangles)
    distance, _ = cKDTree(walt.vertices[index]).query(walt.vertices[used])
    size = np.linalg.norm(np.ptp(walt.vertices, axis=0))
    assert np.median(distance) < 0.015 * size and np.percentile(distance, 99) < 0.05 * size
    # the proxy's triangles face the same way as the target's surface near them
    from faceapp.gui.scene import display_normals, incidence_matrix

    full = display_normals(walt.vertices, np.asarray(walt.triangles), incidence_matrix(walt.triangles,
                                                                                      walt.n_vertices))
    small = display_normals(walt.vertices[index], triangles, incidence_matrix(triangles, proxy.n_vertices))
    assert np.median(np.einsum("ij,ij->i", full[index], small)) > 0.9


def _coverage(mesh_vertices, triangles, proxy) -> float:
    """Median distance of the target's surface vertices to the proxy's, over the target's size."""
    from scipy.spatial import cKDTree

    used = np.unique(triangles)
    distance, _ = cKDTree(mesh_vertices[proxy.vertex_index]).query(mesh_vertices[used])
    return float(np.median(distance) / np.linalg.norm(np.ptp(mesh_vertices, axis=0)))


def test_proxy_does_not_depend_on_units_or_orientation(walt):
    reference = playback_proxy(walt.vertices, walt.triangles, max_triangles=3000)
    for scale in (0.1, 1000.0):  # units: the same proxy (the decimation runs in face-size units)
        scaled = playback_proxy(scale * walt.vertices + 3.0 * scale, walt.triangles, max_triangles=3000)
        overlap = np.intersect1d(reference.vertex_index, scaled.vertex_index).size / reference.n_vertices
        assert overlap > 0.95
    moved = 700.0 * walt.vertices @ _rotation(3).T + np.array([5e3, -2e3, 40.0])
    other = playback_proxy(moved, walt.triangles, max_triangles=3000)  # orientation: as good a proxy
    assert abs(len(other.triangles) - len(reference.triangles)) < 0.05 * len(reference.triangles)
    assert _coverage(moved, walt.triangles, other) < 1.3 * _coverage(walt.vertices, walt.triangles, reference)


def test_small_targets_need_no_proxy_and_clouds_take_an_even_subset(walt):
    assert playback_proxy(walt.vertices, walt.triangles[:PROXY_TRIANGLES]) is None
    assert playback_proxy(walt.vertices[:100]) is None
    cloud = playback_proxy(walt.vertices, None, max_triangles=1000)
    assert len(cloud.triangles) == 0 and 990 <= cloud.n_vertices <= 1000
    gaps = np.diff(cloud.vertex_index)
    assert gaps.max() - gaps.min() <= 1
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        playback_proxy(walt.vertices[:, :2], walt.triangles)
    with pytest.raises(ValueError, match=r"\(f, 3\)"):
        playback_proxy(walt.vertices, walt.triangles[:, :2])


def test_animator_proxy_frames_are_the_full_frames_restricted(walt):
    from faceapp.io.emotions import load_emotions

    rng = np.random.default_rng(0)
    clip = load_emotions()["happiness"]
    names = tuple(clip.keys)  # one delta per AU of the clip
    deltas = (rng.normal(size=(len(names), walt.n_vertices, 3)) * 0.01).astype(np.float32)
    proxy = playback_proxy(walt.vertices, walt.triangles)
    animator = Animator(walt.vertices, names, deltas, proxy)
    for frame in (0, clip.frames // 2, clip.frames - 1):
        full = animator.clip_frame(clip, frame).copy()
        small = animator.clip_frame(clip, frame, proxy=True)
        assert small.shape == (proxy.n_vertices, 3)
        np.testing.assert_allclose(small, full[proxy.vertex_index], atol=1e-6)
        if frame == clip.frames // 2:  # the expression's apex moves the face
            assert np.abs(full - walt.vertices).max() > 1e-3
    assert Animator(walt.vertices, names, deltas).clip_frame(clip, 3, proxy=True).shape == (walt.n_vertices, 3)
