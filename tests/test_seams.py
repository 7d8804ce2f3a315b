"""Texture seams: a file that repeats its vertices along seams (every glTF with UVs, many OBJ
and PLY exporters) is one surface to faceapp: the expressions move both copies of a seam vertex
alike, as on the same mesh without seams, and the target's description counts the surface's
parts, not the seams'."""

from __future__ import annotations

import json

import numpy as np
import pytest

from faceapp.core.geometry import coincident_points
from faceapp.core.mesh import Mesh
from faceapp.io.template import load_template
from faceapp.pipeline.transfer import transfer_to_target
from transfer_cases import ict_head_part, quadrant_islands, with_seams


@pytest.fixture(scope="module")
def template():
    return load_template()


def _grid(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(n*n, 3) vertices and ((n-1)^2, 4) quads of a flat grid."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    quads = [[r * n + c, r * n + c + 1, (r + 1) * n + c + 1, (r + 1) * n + c] for r in range(n - 1) for c in range(n - 1)]
    return vertices, np.array(quads)


def test_coincident_points_in_first_appearance_order():
    points = np.array([[1.0, 0, 0], [0, 0, 0], [1.0, 0, 0], [-0.0, 0, 0], [2.0, 0, 0]])
    first, index = coincident_points(points)
    assert first.tolist() == [0, 1, 4] and index.tolist() == [0, 1, 0, 1, 2]
    first, index = coincident_points(points, labels=[0, 0, 1, 0, 0])
    assert index.tolist() == [0, 1, 2, 1, 3]


def test_welding_joins_seams_but_not_parts_touching_at_a_point():
    vertices, quads = _grid()
    grid = Mesh.from_polygons(vertices, quads)
    split, original = with_seams(grid, (vertices[quads[:, 0], 0] >= 1.5).astype(int))   # a seam down x = 2
    assert split.n_components == 2 and split.n_vertices == 16 + 4
    # a triangle touching the grid at one corner only: a part of its own
    touching = np.array([[3.0, 3.0, 0.0], [4.0, 3.0, 0.0], [4.0, 4.0, 0.0]])
    polygons = [list(q) for q in split.polygons()] + [[split.n_vertices, split.n_vertices + 1, split.n_vertices + 2]]
    mesh = Mesh.from_polygons(np.vstack([split.vertices, touching]), polygons)
    welded, index = mesh.welded()
    assert welded.n_vertices == 16 + 3 and welded.n_components == 2 and mesh.n_components == 3
    assert np.array_equal(welded.vertices[index], mesh.vertices)               # every vertex keeps its place
    assert np.array_equal(index[:split.n_vertices], index[np.searchsorted(original, original)])
    assert welded.n_faces == mesh.n_faces and welded.n_holes == 2               # the grid's rim and the triangle's
    # a shell glued onto inner edges of the grid (as ICT's eye shells onto the lids) is no seam
    shell = np.array([[1.0, 1.0, 0.0], [1.0, 2.0, 0.0], [1.0, 2.0, -1.0], [1.0, 1.0, -1.0]])
    glued = Mesh.from_polygons(np.vstack([vertices, shell]), [list(q) for q in quads] + [[16, 17, 18, 19]])
    assert glued.n_components == 2 and glued.welded() == (glued, None)
    # labels keep coincident vertices apart (a cut's rims); nothing to weld: the mesh itself
    assert mesh.welded(np.arange(mesh.n_vertices))[1] is None
    assert grid.welded() == (grid, None)
    cloud = Mesh.points(np.zeros((5, 3)))
    assert cloud.welded() == (cloud, None)


@pytest.mark.slow
@pytest.mark.parametrize("cut", ["quadrants", "triangle soup"])
def test_expressions_move_both_sides_of_a_seam_alike(template, cut):
    """ICT's head with seams down its midline and across the mouth, or as a triangle soup (every
    triangle with its own three vertices, as some exporters write them): every shape and AU is
    the same as on the head without seams, vertex for vertex. Without the weld they differ by
    0.2% of the largest motion with the quadrants; a registered held-out head as a soup was 12.5%
    of the face size off, and one cut into twelve islands opened its seams by 5% under jawOpen."""
    face = ict_head_part()
    mouth = face.vertices[template.landmark_ict_vertices[list(template.landmark_names).index("lip_upper_mid")]]
    islands = quadrant_islands(face, mouth) if cut == "quadrants" else np.arange(face.n_faces)
    seamed, original = with_seams(face, islands)
    assert seamed.n_components == (4 if cut == "quadrants" else face.n_faces)
    assert seamed.n_vertices > face.n_vertices + 100
    size = float(np.linalg.norm(np.ptp(face.vertices[template.landmark_ict_vertices], axis=0)))
    plain = transfer_to_target(face, template.dense.neutral, template, face_size=size, quality=False)
    split = transfer_to_target(seamed, template.dense.neutral, template, face_size=size, quality=False)
    assert split.target_deltas.shape == (len(plain.names), seamed.n_vertices, 3)
    scale = np.abs(plain.target_deltas).max()
    assert np.abs(split.target_deltas - plain.target_deltas[:, original]).max() <= 1e-5 * scale
    assert split.movement.n_target == seamed.n_vertices
    assert np.array_equal(split.movement.falloff, plain.movement.falloff[original])
    # a direct-animation frame too (unfolded on the welded face)
    frame = split.frame_transfer(template, seamed)(np.asarray(template.dense.deviation("jawOpen")))
    assert np.abs(frame - plain.delta("jawOpen")[original]).max() <= 1e-4 * scale


@pytest.mark.slow
def test_faceapp_run_on_a_glb_with_seams(tmp_path, template):
    """The user's way: a glTF binary with split vertices (written by trimesh), `faceapp info`
    and `faceapp run`: one part, no seam opens in any exported shape, and every shape is the
    one the same face without seams gets, vertex for vertex (registration included)."""
    import trimesh

    from faceapp.cli.main import main
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import load_mesh
    from tools.gltf_validator import assert_valid_gltf

    face = ict_head_part()
    mouth = face.vertices[template.landmark_ict_vertices[list(template.landmark_names).index("lip_upper_mid")]]
    seamed, original = with_seams(face, quadrant_islands(face, mouth))
    target = tmp_path / "face.glb"
    trimesh.Trimesh(seamed.vertices, seamed.triangles, process=False).export(target)
    landmarks = tmp_path / "face.landmarks.json"
    write_landmarks(landmarks, LandmarkSet(tuple(template.landmark_names),
                                           face.vertices[template.landmark_ict_vertices]))
    assert main(["info", str(target), "--json"]) == 0
    out = tmp_path / "run"
    assert main(["run", str(target), "--landmarks", str(landmarks), "--out", str(out), "--export", "shapes,glb",
                 "--emotions", "happiness"]) == 0
    plain_target = tmp_path / "plain.glb"
    trimesh.Trimesh(face.vertices, face.triangles, process=False).export(plain_target)
    plain_out = tmp_path / "plain"
    assert main(["run", str(plain_target), "--landmarks", str(landmarks), "--out", str(plain_out),
                 "--export", "shapes"]) == 0
    report = json.loads((out / "report.json").read_text())
    glb = out / report["outputs"]["glb"][0]
    validation = assert_valid_gltf(glb)                     # the real validator
    assert validation["info"]["hasMorphTargets"] and validation["info"]["animationCount"] >= 1
    assert validation["info"]["totalVertexCount"] == seamed.n_vertices      # the file's own split vertices
    assert report["target"]["parts"] == 1 and report["target"]["repeated_vertices"] == seamed.n_vertices - face.n_vertices
    neutral = load_mesh(target).mesh.vertices
    assert len(neutral) == seamed.n_vertices
    groups = [np.flatnonzero(original == v) for v in np.unique(original[np.bincount(original)[original] > 1])]
    for name in ("jawOpen", "mouthSmile_L", "eyeBlink_R", "AU27"):
        moved = load_mesh(out / "shapes" / f"{name}.ply").mesh.vertices
        assert np.abs(moved - neutral).max() > 0.01 * size_of(neutral)
        gap = max(float(np.ptp(moved[g], axis=0).max()) for g in groups)
        assert gap <= 1e-6 * size_of(neutral), name
        plain = load_mesh(plain_out / "shapes" / f"{name}.ply").mesh.vertices
        assert np.abs(moved - plain[original]).max() <= 1e-5 * size_of(neutral), name


def size_of(points) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))
