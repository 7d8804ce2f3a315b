"""The template face resources: invariants of both levels, landmarks, AU table, loader errors, CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

import faceapp
from faceapp.errors import TemplateError
from faceapp.io.obj import parse_obj
from faceapp.io.template import load_template, template_summary

ICT = faceapp.shared_data_dir() / "ict-facekit" / "FaceXModel"
README_AUS = {1, 2, 4, 5, 6, 7, 9, 10, 11, 12, 14, 15, 16, 17, 18, 20, 22, 24, 27, 28, 29, 30, 33, 45, 61, 62, 63, 64}


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def ict_neutral():
    mesh, _ = parse_obj((ICT / "generic_neutral_mesh.obj").read_text())
    return mesh


def levels(template):
    return (template.coarse, template.dense)


def face_size(template) -> float:
    points = template.coarse.landmark_positions()
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def directed_edges(triangles):
    t = np.asarray(triangles)
    return np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])


def angles(vertices, triangles):
    p = vertices[triangles]
    out = []
    for i in range(3):
        u, w = p[:, (i + 1) % 3] - p[:, i], p[:, (i + 2) % 3] - p[:, i]
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.stack(out, axis=1)


def test_vertex_counts_follow_the_paper(template):
    assert 1100 <= template.coarse.n_vertices <= 1300
    assert 4400 <= template.dense.n_vertices <= 5000
    assert len(template.dense.triangles) == 4 * len(template.coarse.triangles)
    coarse_edges = np.unique(np.sort(directed_edges(template.coarse.triangles), axis=1), axis=0)
    assert template.dense.n_vertices == template.coarse.n_vertices + len(coarse_edges)


@pytest.mark.parametrize("level_name", ["coarse", "dense"])
def test_levels_are_clean_oriented_manifolds_with_rim_and_three_openings(template, level_name):
    level = template.level(level_name)
    n = level.n_vertices
    half = directed_edges(level.triangles)
    # every directed edge once: consistent orientation, at most two triangles per edge
    assert len(np.unique(half, axis=0)) == len(half)
    key = half[:, 0] * n + half[:, 1]
    twin = half[:, 1] * n + half[:, 0]
    boundary = half[~np.isin(key, twin)]
    # every vertex is used, one connected part
    assert np.array_equal(np.unique(level.triangles), np.arange(n))
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(half)), (half[:, 0], half[:, 1])), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1
    # boundary vertices have exactly one outgoing boundary edge (no pinched vertices)
    assert len(np.unique(boundary[:, 0])) == len(boundary)
    # the stored loops are exactly the boundary, each in half-edge order
    following = dict(zip(boundary[:, 0].tolist(), boundary[:, 1].tolist()))
    loops = [level.rim, *level.openings.values()]
    assert sum(len(loop) for loop in loops) == len(boundary)
    for loop in loops:
        for a, b in zip(loop.tolist(), np.roll(loop, -1).tolist()):
            assert following[a] == b
    # Euler characteristic of a disk with three holes
    n_edges = len(np.unique(np.sort(half, axis=1), axis=0))
    assert n - n_edges + len(level.triangles) == 1 - 3
    # no degenerate or sliver triangles; the dense level inherits a few thin ones where a coarse
    # triangle spans a tight fold of the ICT surface (mouth corners, nostrils)
    a = angles(level.neutral, level.triangles)
    smallest = a.min(axis=1)
    assert np.percentile(smallest, 1) > 30.0
    assert np.median(smallest) > 50.0
    if level_name == "coarse":
        assert smallest.min() > 15.0 and a.max() < 140.0
    else:
        assert smallest.min() > 3.0 and np.mean(smallest < 20.0) < 0.002


@pytest.mark.parametrize("level_name", ["coarse", "dense"])
def test_normals_point_out_of_the_face(template, ict_neutral, level_name):
    level = template.level(level_name)
    from faceapp.core.geometry import triangle_normals, vertex_normals

    normals = triangle_normals(level.neutral, level.triangles)
    # compare with the ICT surface normal where each triangle's first corner sits
    region = template.ict_region_triangles
    ict_normals = triangle_normals(ict_neutral.vertices, region)
    agree = np.einsum("ij,ij->i", normals, ict_normals[level.ict_triangles[level.triangles[:, 0]]]) > 0
    assert agree.mean() > 0.99
    # and the ICT face looks forward (+Z) at the nose tip
    nose = template.landmark_index("nose_tip")
    assert vertex_normals(ict_neutral.vertices, ict_neutral.triangles)[template.landmark_ict_vertices[nose], 2] > 0.8


def test_rim_and_openings_are_where_they_belong(template):
    for level in levels(template):
        v = level.neutral
        centre = {name: v[loop].mean(axis=0) for name, loop in level.openings.items()}
        assert centre["eye_L"][0] > 0 > centre["eye_R"][0]  # subject's left is +X
        assert centre["mouth"][1] < min(centre["eye_L"][1], centre["eye_R"][1])
        assert len(level.rim) > max(len(loop) for loop in level.openings.values())
        # the rim runs counter-clockwise seen from the front, starting at the chin's midline
        p = v[level.rim][:, :2]
        assert np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) > 0
        assert abs(v[level.rim[0], 0]) < 1e-6 and v[level.rim[0], 1] == v[level.rim, 1].min()
        for name, loop in level.openings.items():
            upper, lower = level.opening_sides[f"{name}_upper"], level.opening_sides[f"{name}_lower"]
            assert set(upper) | set(lower) == set(loop)
            assert upper[0] == lower[0] == loop[np.argmin(v[loop, 0])]
            assert upper[-1] == lower[-1] == loop[np.argmax(v[loop, 0])]
            assert len(set(upper) & set(lower)) == 2
            # an opening loop starts at its -X corner and runs along the upper side first
            assert loop[0] == upper[0] and loop[1] in set(upper)
            assert v[upper[1:-1], 1].mean() > v[lower[1:-1], 1].mean()
            # the sides run from the -X corner to the +X corner along the loop
            assert v[upper[-1], 0] > v[upper[0], 0]
        # the lids and lips have enough vertices to follow them
        for name in ("mouth_upper", "mouth_lower", "eye_L_upper", "eye_L_lower", "eye_R_upper", "eye_R_lower"):
            assert len(level.opening_sides[name]) >= 10


def test_every_vertex_is_embedded_on_the_ict_neutral_and_deviations_match_the_shapes(template, ict_neutral):
    for level in levels(template):
        assert np.allclose(level.sample_ict(ict_neutral.vertices), level.neutral, atol=1e-9)
    for shape in ("mouthSmile_L", "eyeBlink_R", "jawOpen", "cheekRaiser_L"):
        mesh, _ = parse_obj((ICT / f"{shape}.obj").read_text())
        for level in levels(template):
            expected = level.sample_ict(mesh.vertices) - level.sample_ict(ict_neutral.vertices)
            assert np.allclose(level.deviation(shape), expected, atol=1e-5)
            assert np.abs(expected).max() > 0.05  # the shape really moves the face


def test_shape_names_are_the_ict_expressions(template):
    files = {p.stem for p in ICT.glob("*.obj")}
    expected = {s for s in files if s != "generic_neutral_mesh" and not s.startswith(("identity", "PupilDilate"))}
    assert set(template.shape_names) == expected
    assert len(template.shape_names) == 55
    assert {"cheekRaiser_L", "cheekRaiser_R"} <= set(template.shape_names)
    for level in levels(template):
        assert level.deviations.dtype == np.float32
        assert level.deviations.shape == (55, level.n_vertices, 3)


def test_upsample_is_the_midpoint_stencil(template):
    up = template.upsample
    coarse, dense = template.coarse, template.dense
    assert up.shape == (dense.n_vertices, coarse.n_vertices)
    assert np.allclose(np.asarray(up.sum(axis=1)).ravel(), 1.0)
    n = coarse.n_vertices
    assert np.allclose(up[:n].toarray(), np.eye(n))
    rows = up[n:].tocsr()
    parents = rows.indices.reshape(-1, 2)
    assert np.allclose(rows.data, 0.5)
    coarse_edges = np.unique(np.sort(directed_edges(coarse.triangles), axis=1), axis=0)
    assert np.array_equal(np.unique(np.sort(parents, axis=1), axis=0), coarse_edges)
    # dense triangles are the four children of each coarse triangle: every dense edge joins a
    # vertex to a midpoint of one of its coarse edges or two midpoints of one coarse triangle
    placed = up @ coarse.neutral
    assert np.allclose(placed[n:], 0.5 * (coarse.neutral[parents[:, 0]] + coarse.neutral[parents[:, 1]]))
    assert np.allclose(dense.neutral[:n], coarse.neutral)
    # the projection onto the curved face moves the midpoints only a little
    offset = np.linalg.norm(dense.neutral - placed, axis=1)
    assert np.percentile(offset, 99) < 0.01 * face_size(template) * 1.5
    assert offset.max() < 0.03 * face_size(template)


def test_dense_boundary_vertices_lie_on_the_ict_boundary(template, ict_neutral):
    from faceapp.core.mesh import Mesh

    region = template.ict_region_triangles
    ict_face = Mesh.from_triangles(ict_neutral.vertices[: region.max() + 1], region)
    ict_boundary = set(np.concatenate(ict_face.boundary_loops).tolist())
    for level in levels(template):
        for loop in [level.rim, *level.openings.values()]:
            corners = region[level.ict_triangles[loop]]
            used = level.ict_barycentric[loop] > 1e-9
            for row, mask in zip(corners, used):
                assert set(row[mask].tolist()) <= ict_boundary


def test_landmarks_lie_on_both_levels_at_their_ict_vertices(template, ict_neutral):
    names = template.landmark_names
    assert len(names) == 44 and len(set(names)) == 44
    size = face_size(template)
    target = ict_neutral.vertices[template.landmark_ict_vertices]
    # the levels are piecewise flat approximations of the ICT surface: their chordal error bounds
    # how far the closest point can be (coarse ~0.7 cm edges, dense half that)
    for level, tolerance in zip(levels(template), (0.015, 0.006)):
        positions = level.landmark_positions()
        assert np.linalg.norm(positions - target, axis=1).max() < tolerance * size
        assert np.all(level.landmark_barycentric >= 0)
        assert np.allclose(level.landmark_barycentric.sum(axis=1), 1.0)
        # positions follow any deformation of the level
        moved = level.neutral + np.array([1.0, 2.0, 3.0])
        assert np.allclose(level.landmark_positions(moved), positions + np.array([1.0, 2.0, 3.0]))
    counts = {}
    for region in template.landmark_regions:
        counts[region] = counts.get(region, 0) + 1
    assert counts == {"brows": 10, "nose_bridge": 4, "nose_base": 5, "eyes": 12, "lips": 12, "chin": 1}


def test_landmark_sides_match_the_shapes_sides(template):
    """_L landmarks lie on the side ICT's _L shapes move (the subject's left, +X)."""
    positions = template.coarse.landmark_positions()
    smile_left = np.linalg.norm(template.coarse.deviation("mouthSmile_L"), axis=1)
    left_x = (template.coarse.neutral[:, 0] * smile_left).sum() / smile_left.sum()
    assert left_x > 0
    for name, position in zip(template.landmark_names, positions):
        if name.endswith("_L"):
            assert position[0] > 0, name
        elif name.endswith("_R"):
            assert position[0] < 0, name
        else:
            assert abs(position[0]) < 0.002 * face_size(template), name
    p = dict(zip(template.landmark_names, positions))
    assert p["eye_outer_R"][0] < p["eye_inner_R"][0] < 0 < p["eye_inner_L"][0] < p["eye_outer_L"][0]
    assert p["eye_upper_outer_L"][1] > p["eye_lower_outer_L"][1]
    assert p["lip_upper_mid"][1] > p["lip_lower_mid"][1] > p["chin"][1]
    assert p["nose_tip"][2] == max(q[2] for q in positions)
    assert p["brow_inner_L"][1] > p["eye_upper_inner_L"][1]


def test_au_table_has_every_ict_au_with_sides_and_arkit_names(template):
    entries = {a.key: a for a in template.aus}
    assert len(entries) == len(template.aus)
    assert {a.au for a in template.aus} == README_AUS
    assert {"AU30L", "AU30R"} <= set(entries) and "AU30" not in entries
    assert entries["AU12"].shapes == {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}
    assert entries["AU12L"].shapes == {"mouthSmile_L": 1.0} and entries["AU12L"].side == "L"
    assert entries["AU12L"].arkit == "mouthSmileLeft"
    assert entries["AU12"].arkit is None and entries["AU12"].arkit_shapes == {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}
    assert entries["AU1"].arkit == "browInnerUp" and entries["AU1L"].arkit is None
    assert entries["AU27"].arkit == "jawOpen" and entries["AU27"].name == "Mouth stretch"
    assert entries["AU61"].shapes == {"eyeLookOut_L": 1.0, "eyeLookIn_R": 1.0}
    assert entries["AU6-raiser"].arkit is None and entries["AU6-raiser"].arkit_shapes == {}
    for entry in template.aus:
        assert entry.side in ("L", "R", "both")
        assert entry.name
        assert set(entry.shapes) <= set(template.shape_names)
        if len(entry.shapes) == 2 and all(s.endswith(("_L", "_R")) for s in entry.shapes) and entry.au not in (61, 62):
            base, dash, variant = entry.key.partition("-")
            assert f"{base}L{dash}{variant}" in entries and f"{base}R{dash}{variant}" in entries
    # an AU's deviation is its shapes' sum and the unilateral ones act on their side
    for level in levels(template):
        both = template.au_deviation(level, "AU12")
        assert np.allclose(both, level.deviation("mouthSmile_L") + level.deviation("mouthSmile_R"), atol=1e-6)
        left = np.linalg.norm(template.au_deviation(level.name, "AU12L"), axis=1)
        assert (level.neutral[:, 0] * left).sum() / left.sum() > 0
    with pytest.raises(KeyError):
        template.au("AU99")


def test_arrays_are_read_only_and_loading_is_cached(template):
    assert load_template() is template
    with pytest.raises(ValueError):
        template.coarse.neutral[0, 0] = 1.0
    with pytest.raises(ValueError):
        template.dense.deviations[0, 0, 0] = 1.0


def copy_resources(tmp_path):
    folder = tmp_path / "template"
    shutil.copytree(faceapp.resources_dir() / "template", folder)
    return folder


def test_missing_or_broken_resources_raise_template_error(tmp_path):
    with pytest.raises(TemplateError, match="not found"):
        load_template(tmp_path / "nowhere")
    folder = copy_resources(tmp_path / "a")
    (folder / "template.npz").write_bytes((folder / "template.npz").read_bytes()[:1000])
    with pytest.raises(TemplateError, match="unreadable"):
        load_template(folder)
    folder = copy_resources(tmp_path / "h")
    (folder / "head.npz").write_bytes((folder / "head.npz").read_bytes()[:1000])
    with pytest.raises(TemplateError, match="head.npz"):
        load_template(folder)
    folder = copy_resources(tmp_path / "i")
    (folder / "head.npz").unlink()                  # optional: the registration then fits the face alone
    assert load_template(folder).head is None
    folder = copy_resources(tmp_path / "b")
    (folder / "landmarks.json").unlink()
    with pytest.raises(TemplateError, match="missing"):
        load_template(folder)
    folder = copy_resources(tmp_path / "c")
    doc = json.loads((folder / "landmarks.json").read_text())
    doc["landmarks"] = doc["landmarks"][:40]
    (folder / "landmarks.json").write_text(json.dumps(doc))
    with pytest.raises(TemplateError, match="44"):
        load_template(folder)
    folder = copy_resources(tmp_path / "d")
    doc = json.loads((folder / "aus.json").read_text())
    doc["aus"][0]["shapes"] = {"noSuchShape": 1.0}
    (folder / "aus.json").write_text(json.dumps(doc))
    with pytest.raises(TemplateError, match="unknown shapes"):
        load_template(folder)
    folder = copy_resources(tmp_path / "e")
    (folder / "template.json").write_text("{not json")
    with pytest.raises(TemplateError):
        load_template(folder)


def run_cli(*arguments, env=None):
    return subprocess.run([sys.executable, "-m", "faceapp", *arguments], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=120)


def test_cli_info_template_json_prints_the_summary():
    result = run_cli("info", "--template", "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary == json.loads(json.dumps(template_summary()))
    assert isinstance(summary["coarse_vertices"], int) and isinstance(summary["dense_vertices"], int)
    for level in ("coarse", "dense"):
        path = summary["neutral_meshes"][level]
        mesh, _ = parse_obj(open(path).read())
        assert mesh.n_vertices == summary[f"{level}_vertices"]
    assert len(summary["landmarks"]) == 44
    assert all(set(entry) >= {"name", "ict_vertex"} and isinstance(entry["ict_vertex"], int) for entry in summary["landmarks"])
    for au in summary["aus"]:
        assert isinstance(au["au"], int) and isinstance(au["name"], str) and au["side"] in ("L", "R", "both")
        assert all(isinstance(w, float) for w in au["shapes"].values())
        assert au["arkit"] is None or isinstance(au["arkit"], str)
    assert len(summary["shapes"]) == 55


def test_cli_info_template_text_and_errors(tmp_path):
    result = run_cli("info", "--template")
    assert result.returncode == 0 and "landmarks" in result.stdout and "AU12L" in result.stdout
    broken = run_cli("info", "--template", env={"FACEAPP_RESOURCES": str(tmp_path)})
    assert broken.returncode == 1
    assert broken.stderr.count("\n") == 1 and "template resources not found" in broken.stderr


def test_opening_side_labels_separate_upper_and_lower_lips_and_lids(template):
    for level in levels(template):
        size = face_size(template)
        for opening in ("mouth", "eye_L", "eye_R"):
            labels = level.opening_side_labels(opening, radius=0.05 * size)
            upper = level.opening_sides[f"{opening}_upper"][1:-1]
            lower = level.opening_sides[f"{opening}_lower"][1:-1]
            assert np.all(labels[upper] == 1) and np.all(labels[lower] == -1)
            centre = level.neutral[level.openings[opening]].mean(axis=0)
            near = labels != 0
            assert 0 < near.sum() < level.n_vertices / 4
            # labelled vertices above the opening's centre are upper, below are lower (away from the corners)
            v = level.neutral
            width = np.ptp(v[level.openings[opening], 0])
            middle = near & (np.abs(v[:, 0] - centre[0]) < 0.3 * width)
            assert np.all(labels[middle & (v[:, 1] > centre[1] + 0.01 * size) & (v[:, 2] > centre[2])] == 1)
            assert np.all(labels[middle & (v[:, 1] < centre[1] - 0.01 * size) & (v[:, 2] > centre[2])] == -1)
    with pytest.raises(KeyError):
        template.coarse.opening_side_labels("nose")


def test_all_55_deviations_are_the_sampled_shapes(template, ict_neutral):
    """Every stored deviation equals its ICT shape sampled through the embedding (shapes read with
    the build's fast v-line reader, which the previous test cross-checks against parse_obj)."""
    from faceapp.tools.build_template import read_obj_vertices

    base = {level.name: level.sample_ict(ict_neutral.vertices) for level in levels(template)}
    for shape in template.shape_names:
        vertices = read_obj_vertices(ICT / f"{shape}.obj")
        assert vertices.shape == ict_neutral.vertices.shape
        for level in levels(template):
            assert np.allclose(level.deviation(shape), level.sample_ict(vertices) - base[level.name], atol=1e-5), shape
