"""Closest points, metrics and the registration generator (yields, cancels, deterministic)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from faceapp.core import metrics
from faceapp.core.correspondence import (SurfaceIndex, closest_barycentric, closest_on_segments, compatible_matches,
                                        match_openings, surface_samples)
from faceapp.core.nonrigid import RegistrationOptions, RegistrationResult, register, register_iter

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import ground_truth  # noqa: E402


@pytest.fixture(scope="module")
def case(template):
    return ground_truth.make_case("remesh5k_A", template)


# ---------------------------------------------------------------------- correspondence
@pytest.mark.parametrize("subdivisions", [1, 4])
def test_surface_index_is_exact_on_sparse_and_dense_meshes(subdivisions):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] < 0.5         # open: a boundary loop
    mesh = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    index = SurfaceIndex(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3000, 3))
    q *= rng.uniform(0.7, 1.3, (3000, 1)) / np.linalg.norm(q, axis=1, keepdims=True)
    matches = index.closest(q)
    _, distance, _ = trimesh.proximity.closest_point(mesh, q)
    np.testing.assert_allclose(matches.distances, distance, atol=1e-9)
    # matches beyond the cut land on the boundary, the others do not
    assert matches.on_boundary[q[:, 2] > 0.9].all()
    assert not matches.on_boundary[(q[:, 2] < 0.0)].any()
    np.testing.assert_allclose(np.linalg.norm(matches.normals, axis=1), 1.0)


def test_closest_points_on_triangles_match_trimesh_in_every_region_and_on_degenerate_ones():
    rng = np.random.default_rng(3)
    corners = rng.normal(size=(4000, 3, 3))
    corners[:200, 2] = corners[:200, 0] + 0.5 * (corners[:200, 1] - corners[:200, 0])   # segments
    corners[200:300, 1] = corners[200:300, 2] = corners[200:300, 0]                     # points
    corners[300:400, 2] = corners[300:400, 1]                                           # two corners equal
    points = corners.mean(axis=1) + rng.normal(scale=2.0, size=(4000, 3))              # all regions
    bary = closest_barycentric(corners[:, 0], corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], points)
    assert np.isfinite(bary).all() and (bary >= -1e-12).all()
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    ours = np.einsum("mk,mkd->md", bary, corners)
    theirs = trimesh.triangles.closest_point(corners[400:], points[400:])
    np.testing.assert_allclose(ours[400:], theirs, atol=1e-9)
    # degenerate triangles: the closest point of the segment / point they are
    seg_a, seg_b = corners[:200, 0], corners[:200, 1]
    t = np.clip(np.einsum("ij,ij->i", points[:200] - seg_a, seg_b - seg_a)
                / np.einsum("ij,ij->i", seg_b - seg_a, seg_b - seg_a), 0, 1)
    np.testing.assert_allclose(ours[:200], seg_a + t[:, None] * (seg_b - seg_a), atol=1e-9)
    np.testing.assert_allclose(ours[200:300], corners[200:300, 0], atol=1e-12)


def test_surface_samples_are_deterministic_and_cover_every_triangle():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    a, ta = surface_samples(sphere.vertices, sphere.faces, 5000)
    b, tb = surface_samples(sphere.vertices, sphere.faces, 5000)
    np.testing.assert_array_equal(a, b)
    assert set(np.unique(ta)) == set(range(len(sphere.faces)))
    assert len(a) >= 5000 * 0.9


def test_point_cloud_normals_are_the_neighbourhoods_pca_normals_far_from_the_origin():
    from faceapp.core.geometry import kd_tree, point_cloud_normals

    rng = np.random.default_rng(4)
    points = rng.normal(0, 1, (3000, 3)) * [1.0, 0.7, 0.05] + 1e4      # a noisy slab, far out
    _, index = kd_tree(points).query(points, k=16)
    local = points[np.asarray(index, dtype=np.int64)]
    local -= local.mean(axis=1, keepdims=True)
    reference = np.linalg.eigh(np.einsum("mki,mkj->mij", local, local))[1][:, :, 0]
    ours = point_cloud_normals(points, 16, index)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", ours, reference)), 1.0, atol=1e-9)


def test_point_cloud_index_estimates_normals_and_boundary():
    rng = np.random.default_rng(1)
    grid = np.stack(np.meshgrid(np.linspace(-1, 1, 60), np.linspace(-1, 1, 60)), -1).reshape(-1, 2)
    points = np.column_stack([grid, 0.05 * np.sin(grid[:, 0])]) + rng.normal(0, 1e-3, (len(grid), 3))
    index = SurfaceIndex(points)
    assert index.is_points
    assert np.abs(index.vertex_normals[:, 2]).min() > 0.9
    edge = (np.abs(grid) > 0.98).any(axis=1)
    inner = (np.abs(grid) < 0.9).all(axis=1)
    assert index.boundary_vertex[edge].mean() > 0.8
    assert index.boundary_vertex[inner].mean() < 0.05
    matches = index.closest(points[inner][:10] + [0, 0, 0.01])
    keep = compatible_matches(matches, points[inner][:10], np.tile([0, 0, 1.0], (10, 1)), 0.1)
    assert keep.all()
    far = compatible_matches(matches, points[inner][:10], np.tile([0, 0, 1.0], (10, 1)), 0.001)
    assert not far.any()


def test_smallest_eigenvectors_agree_with_eigh_and_fall_back_where_ill_defined():
    """The closed-form normals of point neighbourhoods: eigh's eigenvector (up to sign) on flat
    patches in any orientation, and an exact eigenvector of the smallest eigenvalue on lines,
    isotropic blobs, a single repeated point and tiny or huge units."""
    from faceapp.core.geometry import smallest_eigenvectors

    rng = np.random.default_rng(7)
    rotations = np.linalg.qr(rng.normal(size=(400, 3, 3)))[0]
    patches = (rng.normal(size=(400, 16, 3)) * [1.0, 0.7, 0.02]) @ rotations
    lines = (rng.normal(size=(20, 16, 3)) * [1.0, 1e-9, 1e-9]) @ rotations[:20]
    blobs = rng.normal(size=(20, 16, 3))
    repeated = np.zeros((5, 16, 3)) + rng.normal(size=(5, 1, 3))
    points = np.concatenate([patches, lines, blobs, repeated])
    points = np.concatenate([points, points * 1e-4, points * 1e4])
    centred = points - points.mean(axis=1, keepdims=True)
    covariance = np.einsum("mki,mkj->mij", centred, centred)
    vectors = smallest_eigenvectors(covariance)
    values, reference = np.linalg.eigh(covariance)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-12)
    flat = np.zeros(len(points) // 3, bool)
    flat[:400] = True
    flat = np.tile(flat, 3)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", vectors[flat], reference[flat, :, 0])), 1.0, atol=1e-9)
    scale = np.maximum(np.abs(values).max(axis=1), 1e-300)
    residual = np.linalg.norm(np.einsum("mij,mj->mi", covariance, vectors) - values[:, :1] * vectors, axis=1)
    assert (residual <= 1e-9 * scale).all()


def test_vertex_normals_of_a_moving_mesh_are_the_plain_function_s_numbers(template):
    """VertexNormals (the registration's per-iteration normals) gives vertex_normals' values bit
    for bit, with unused vertices and a degenerate triangle zero rather than NaN."""
    from faceapp.core.geometry import VertexNormals, vertex_normals

    rng = np.random.default_rng(3)
    triangles = np.vstack([np.asarray(template.coarse.triangles), [[0, 0, 1]]])    # one degenerate
    n = len(template.coarse.neutral) + 1                                              # one vertex unused
    normals_of = VertexNormals(triangles, n)
    for _ in range(3):
        vertices = np.vstack([template.coarse.neutral, [[9.0, 9.0, 9.0]]]) * rng.uniform(0.01, 100)
        vertices = vertices + rng.normal(scale=1e-3, size=vertices.shape)
        normals = normals_of(vertices)
        assert np.array_equal(normals, vertex_normals(vertices, triangles))
        assert np.isfinite(normals).all() and not normals[-1].any()
        np.testing.assert_allclose(np.linalg.norm(normals[:-1], axis=1), 1.0, atol=1e-12)
    with pytest.raises(ValueError):
        VertexNormals(triangles, n - 2)


def test_holes_are_boundary_curves_and_match_openings_of_their_place_and_size():
    """A grid with two square holes: two hole curves and the outer rim; an opening near a hole
    and of its size is matched onto the hole's edge (exact closest points), one twice the size,
    far off, or wanting a curve a better-centred opening took is not."""
    plane = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(
        np.array([[0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]), 0.05))
    plane.merge_vertices()
    centres = plane.triangles_center
    holes = [np.array([1.0, 1.0, 0.0]), np.array([3.0, 1.0, 0.0])]
    cut = np.zeros(len(plane.faces), bool)
    for c in holes:
        cut |= np.abs(centres[:, :2] - c[:2]).max(axis=1) < 0.3
    plane.update_faces(~cut)
    plane.remove_unreferenced_vertices()
    index = SurfaceIndex(plane.vertices, plane.faces)
    curves = index.boundary_curves
    assert len(curves) == 3
    rim = max(curves, key=lambda c: c.radius)
    assert rim.radius > 1.0 and sorted(round(float(c.centre[0]), 1) for c in curves if c is not rim) == [1.0, 3.0]
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    near = holes[0] + [0.05, 0.02, 0.01] + 0.3 * ring                 # the first hole's place and size
    twice = holes[1] + 0.6 * ring                                      # the second hole's place, twice its size
    far = np.array([2.0, 1.0, 0.0]) + 0.3 * ring                       # between the holes
    second = holes[0] + [0.12, 0.0, 0.0] + 0.3 * ring                  # the first hole, less centred
    matched = match_openings([near, twice, far, second], curves)
    assert matched[1] is None and matched[2] is None and matched[3] is None
    points, distances = matched[0]
    hole = min(curves, key=lambda c: np.linalg.norm(c.centre - holes[0]))
    np.testing.assert_allclose(np.abs(points[:, :2] - holes[0][:2]).max(axis=1), 0.3, atol=0.05)
    expected, expected_distances = closest_on_segments(near, hole.starts, hole.ends)
    np.testing.assert_allclose(points, expected)
    np.testing.assert_allclose(distances, np.linalg.norm(points - near, axis=1))
    # the segment projection itself: interior feet and clamped ends
    foot, d = closest_on_segments(np.array([[0.5, 1.0, 0.0], [2.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 0.0]]),
                                  np.array([[1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(foot, [[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(d, [1.0, 1.0])
    assert SurfaceIndex(plane.vertices).boundary_curves == []


def test_template_eyes_follow_the_target_s_eye_holes_when_their_landmarks_are_off(case, template):
    """The ground-truth face has holes at its eyes and mouth. With the eye landmarks moved 2% of
    the face size outward, the template's eye openings still end on the holes' edges when
    openings are matched onto holes, and farther off without it."""
    landmarks = case.landmarks.copy()
    names = list(template.landmark_names)
    eyes = [i for i, n in enumerate(names) if n.startswith("eye_")]
    centre = landmarks[eyes].mean(axis=0)
    outward = landmarks[eyes] - centre
    landmarks[eyes] += 0.02 * case.face_size * outward / np.linalg.norm(outward, axis=1, keepdims=True)
    index = SurfaceIndex.from_mesh(case.mesh)
    eye_curves = [c for c in index.boundary_curves
                  if min(np.linalg.norm(c.centre - case.true_landmarks[names.index(f"eye_inner_{side}")])
                         for side in "LR") < 0.1 * case.face_size]
    assert len(eye_curves) == 2

    def gap(options):
        dense = register(index, landmarks, template, options).dense
        loops = [dense[np.asarray(template.dense.openings[name])] for name in ("eye_L", "eye_R")]
        return max(float(np.median(np.min([closest_on_segments(loop, c.starts, c.ends)[1] for c in eye_curves],
                                          axis=0))) for loop in loops) / case.face_size

    matched, unmatched = gap(RegistrationOptions()), gap(RegistrationOptions(match_openings=False))
    assert matched < 0.002 < unmatched


# ---------------------------------------------------------------------- metrics
def test_face_size_and_summaries():
    lm = np.array([[0, 0, 0], [3, 4, 0], [1, 1, 12.0]])
    assert metrics.face_size(lm) == pytest.approx(13.0)
    s = metrics.error_summary(np.arange(101.0), 10.0)
    assert s["mean"] == pytest.approx(5.0) and s["max"] == pytest.approx(10.0) and s["p95"] == pytest.approx(9.5)


def test_flipped_triangles_ignore_global_rotation_and_count_real_flips():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = sphere.vertices, sphere.faces
    from scipy.spatial.transform import Rotation

    turned = v @ Rotation.from_euler("x", 180, degrees=True).as_matrix().T * 7.0
    assert metrics.flipped_triangles(v, turned, f) == 0
    folded = v.copy()
    top = folded[:, 2] > 0.8
    folded[top, 0] *= -1.0                     # mirror the cap: its triangles turn over
    assert metrics.flipped_triangles(v, folded, f) > 0
    collapsed = v.copy()
    collapsed[f[0]] = collapsed[f[0][0]]
    assert metrics.flipped_triangle_mask(v, collapsed, f)[0]


# ---------------------------------------------------------------------- the generator
def test_register_iter_yields_every_stage_and_returns_the_result(case, template):
    index = SurfaceIndex.from_mesh(case.mesh)
    generator = register_iter(index, case.landmarks, template)
    steps = []
    while True:
        try:
            steps.append(next(generator))
        except StopIteration as stop:
            result = stop.value
            break
    stages = [s.stage for s in steps]
    assert stages[0] == "rigid" and "affine" in stages and "coarse" in stages and stages[-1] == "dense"
    assert stages == sorted(stages, key=["rigid", "affine", "coarse", "dense"].index)
    for s in steps:
        level = template.coarse if s.level == "coarse" else template.dense
        assert s.vertices.shape == (level.n_vertices, 3)
    # yielded arrays are fresh copies: changing one changes nothing else
    steps[-1].vertices[:] = 0
    assert isinstance(result, RegistrationResult)
    assert np.abs(result.dense).max() > 0
    assert result.iterations["coarse"] == sum(s.stage == "coarse" for s in steps)
    assert result.dense.shape == (template.dense.n_vertices, 3)
    assert set(result.timings_s) == {"rigid", "affine", "nonrigid_coarse", "nonrigid_dense"}
    assert result.landmark_residuals.max() < 0.02


def test_register_iter_can_be_cancelled_between_yields(case, template):
    index = SurfaceIndex.from_mesh(case.mesh)
    generator = register_iter(index, case.landmarks, template)
    seen = []
    for step in generator:
        seen.append(step.stage)
        if step.stage == "coarse":
            generator.close()
            break
    assert seen[-1] == "coarse" and "dense" not in seen
    with pytest.raises(StopIteration):
        next(generator)


def test_registration_is_deterministic(case, template):
    options = RegistrationOptions(dense=False)
    a = register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template, options)
    b = register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template, options)
    np.testing.assert_array_equal(a.coarse, b.coarse)
    np.testing.assert_array_equal(a.dense, b.dense)


def test_options_are_validated():
    with pytest.raises(ValueError, match="smoothness"):
        RegistrationOptions(smoothness="rubber")
    with pytest.raises(ValueError, match="coarse schedule"):
        RegistrationOptions(coarse_schedule=())
    options = RegistrationOptions(coarse_schedule=((10, 10, 3),))
    assert options.coarse_schedule[0].stiffness == 10
    assert replace(options, smoothness="membrane").smoothness == "membrane"


@pytest.mark.parametrize("smoothness", ["membrane", "edge_length", "gradient"])
def test_other_smoothness_terms_fit_too(case, template, smoothness):
    options = RegistrationOptions(smoothness=smoothness, dense=False)
    result = register(SurfaceIndex.from_mesh(case.mesh), case.landmarks, template, options)
    error = metrics.correspondence_errors(result.coarse, case.true_positions["coarse"]) / case.face_size
    assert np.percentile(error, 95) < 0.05


def test_a_search_radius_skips_far_points_and_keeps_near_ones_exact():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    index = SurfaceIndex(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    near, far = directions * 1.05, directions * 3.0
    points = np.concatenate([near, far])
    bounded = index.closest(points, search_radius=0.5)
    unbounded = index.closest(points)
    np.testing.assert_allclose(bounded.distances[:500], unbounded.distances[:500], atol=1e-12)
    np.testing.assert_array_equal(bounded.triangles[:500], unbounded.triangles[:500])
    assert np.isinf(bounded.distances[500:]).all()
    assert not compatible_matches(bounded, points, np.concatenate([directions, directions]),
                                  max_distance=1.0)[500:].any()
    cloud = SurfaceIndex(sphere.vertices)
    assert np.isinf(cloud.closest(far, search_radius=0.5).distances).all()


def test_the_head_level_holds_the_rim_where_the_face_alone_extrapolates(template):
    """The coarse stage on the template's head level (ears, jaw, skull): the observer sees the
    face's coarse vertices, and the rim's correspondence is far better than the face mask's."""
    assert template.head is not None and template.head_to_coarse.shape == (template.coarse.n_vertices,
                                                                            template.head.n_vertices)
    case = ground_truth.make_case("remesh20k_B", template)
    index = SurfaceIndex.from_mesh(case.mesh)
    steps = []
    generator = register_iter(index, case.landmarks, template, RegistrationOptions())
    try:
        while True:
            steps.append(next(generator))
    except StopIteration as done:
        head = done.value
    assert {len(s.vertices) for s in steps if s.level == "coarse"} == {template.coarse.n_vertices}
    face = register(index, case.landmarks, template, RegistrationOptions(coarse_extent="face"))
    p95 = {name: np.percentile(metrics.correspondence_errors(r.dense, case.true_positions["dense"]), 95)
           / case.face_size for name, r in (("head", head), ("face", face))}
    assert p95["head"] < 0.6 * p95["face"]
    assert head.head_fitted and head.head_coverage > 0.5 and not face.head_fitted
    assert metrics.flipped_triangles(template.dense.neutral, head.dense, template.dense.triangles) == 0


def test_a_face_only_scan_is_fitted_with_the_face_mask_alone(template):
    """Cut to the face, the same target has nothing for the head's ears, skull and neck: the head
    is not fitted (fitting it there measured worse than the mask) and the result is the mask's."""
    from scipy.spatial import cKDTree

    from faceapp.core.mesh import Mesh

    case = ground_truth.make_case("remesh5k_A", template)
    triangles = case.mesh.triangles
    near = cKDTree(case.true_positions["dense"]).query(case.mesh.vertices[triangles].mean(axis=1))[0]
    face_only = SurfaceIndex.from_mesh(Mesh.from_triangles(case.mesh.vertices, triangles[near < 0.01 * case.face_size]))
    result = register(face_only, case.landmarks, template, RegistrationOptions(dense=False))
    assert not result.head_fitted and result.head_coverage < 0.1
    mask = register(face_only, case.landmarks, template, RegistrationOptions(dense=False, coarse_extent="face"))
    np.testing.assert_array_equal(result.coarse, mask.coarse)


def test_boundary_edge_flags_mark_the_edges_one_triangle_uses():
    """A 3x3 grid has 12 boundary edges; an edge three triangles share (non-manifold) is not one;
    a closed tetrahedron has none. Same answer as counting with numpy's unique."""
    from faceapp.core.geometry import boundary_edge_flags, triangle_edge_pairs, unique_pairs

    index = np.arange(16).reshape(4, 4)
    a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    grid = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    flags = boundary_edge_flags(grid)
    _, counts, inverse = unique_pairs(triangle_edge_pairs(grid))
    np.testing.assert_array_equal(flags, (counts[inverse] == 1).reshape(3, -1).T)
    assert flags.sum() == 12
    fin = np.vstack([grid, [[0, 5, 16]]])                   # a third triangle on the inner edge 0-5
    with_fin = boundary_edge_flags(fin)
    assert with_fin[:len(grid)].sum() == 12 and with_fin[-1].tolist() == [False, True, True]
    tetrahedron = np.array([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    assert not boundary_edge_flags(tetrahedron).any()
    assert boundary_edge_flags(np.zeros((0, 3), int)).shape == (0, 3)
