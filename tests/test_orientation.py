"""Polygons wound every which way (some exporters, decimators and surface reconstructions write
them so): faceapp finds one front side of the surface, and fits, proposes and animates the face
as if the file were wound consistently."""

from __future__ import annotations

import numpy as np
import pytest

from faceapp.core.geometry import consistently_oriented, triangle_normals
from faceapp.core.mesh import Mesh
from faceapp.io.template import load_template
from transfer_cases import ict_head_part


@pytest.fixture(scope="module")
def template():
    return load_template()


def _flipped(triangles, which):
    out = np.array(triangles, copy=True)
    out[which] = out[which][:, ::-1]
    return out


def _agreement(vertices, triangles, reference) -> np.ndarray:
    """(t,) float: +1 where a triangle faces like the reference's, -1 where it faces the other way."""
    return np.sign(np.einsum("ij,ij->i", triangle_normals(vertices, triangles), triangle_normals(vertices, reference)))


def test_windings_are_made_consistent_keeping_the_side_most_of_the_area_faces():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = sphere.vertices, sphere.faces
    assert np.array_equal(consistently_oriented(v, f), f)                    # consistent: unchanged
    assert np.array_equal(consistently_oriented(v, f[:, ::-1]), f[:, ::-1])  # inward all over: stays inward
    scattered = _flipped(f, np.random.default_rng(0).random(len(f)) < 0.3)
    assert (_agreement(v, consistently_oriented(v, scattered), f) == 1).all()
    most = _flipped(f, np.random.default_rng(1).random(len(f)) < 0.7)         # most of it wound inward
    assert (_agreement(v, consistently_oriented(v, most), f) == -1).all()
    # two separate patches are oriented each on its own
    second = f + len(v)
    both = np.vstack([scattered, _flipped(second, np.arange(len(second)) < len(second) // 3)])
    oriented = consistently_oriented(np.vstack([v, v + 5.0]), both)
    assert (_agreement(np.vstack([v, v + 5.0]), oriented, np.vstack([f, second])) == 1).all()


@pytest.mark.slow
def test_a_face_wound_every_which_way_is_fitted_and_animated_as_a_consistent_one(template):
    """ICT's head with 30% of its triangles wound the other way: the same registration and the
    same shapes as the consistently wound head. Without orienting them, on a held-out identity's
    head, the shapes differed by up to 8% of the face size (22% with the left half wound inward)."""
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.pipeline.register import run_registration
    from faceapp.pipeline.transfer import transfer_to_target

    head = ict_head_part()
    mixed = Mesh.from_triangles(head.vertices, _flipped(head.triangles, np.random.default_rng(2).random(len(head.triangles)) < 0.3))
    landmarks = LandmarkSet(tuple(template.landmark_names), head.vertices[template.landmark_ict_vertices])
    size = float(np.linalg.norm(np.ptp(landmarks.positions, axis=0)))
    results = {}
    for label, mesh in (("consistent", Mesh.from_triangles(head.vertices, head.triangles)), ("mixed", mixed)):
        registration = run_registration(mesh, landmarks, template=template)
        transfer = transfer_to_target(mesh, registration.result.dense, template, face_size=size, quality=False)
        results[label] = (registration.result.dense, transfer.target_deltas)
    assert np.abs(results["mixed"][0] - results["consistent"][0]).max() <= 1e-6 * size
    assert np.abs(results["mixed"][1] - results["consistent"][1]).max() <= 1e-5 * size


def test_faceapp_info_counts_the_triangles_wound_the_other_way(tmp_path, capsys):
    import json

    import trimesh

    from faceapp.cli.main import main
    from faceapp.io.meshes import save_mesh

    sphere = trimesh.creation.icosphere(subdivisions=3)
    turned = np.random.default_rng(3).random(len(sphere.faces)) < 0.2
    path = tmp_path / "mixed.ply"
    save_mesh(Mesh.from_triangles(sphere.vertices, _flipped(sphere.faces, turned)), path)
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["turned_triangles"] == int(turned.sum())
    assert main(["info", str(path)]) == 0
    assert f"{int(turned.sum())} triangles wound against the rest of their surface" in capsys.readouterr().out
