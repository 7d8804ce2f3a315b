"""``faceapp info TARGET`` and the orientation heuristic it reports, on the shared targets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from faceapp.cli.main import main
from faceapp.core.orientation import estimate_orientation
from faceapp.io.meshes import load_mesh

# Orientation as data/README.md states it (old-man-max faces -Z, demosthenes +Z, nefertiti Z up,
# male-head Y up, ICT Y up and +Z forward); the other axis of each pair read off renderings.
KNOWN = {
    "old-man-max": ("+Y", "-Z"),
    "demosthenes": ("+Y", "+Z"),
    "nefertiti": ("+Z", "-Y"),
    "male-head": ("+Y", "+Z"),
    "walt-head": ("+Y", "+Z"),
    "mediapipe-canonical": ("+Y", "+Z"),
}


@pytest.mark.parametrize("folder", sorted(KNOWN))
def test_orientation_of_shared_targets(folder, target_file):
    mesh = load_mesh(target_file(folder)).mesh
    found = estimate_orientation(mesh.vertices, mesh.triangles)
    assert (found.up_axis, found.forward_axis) == KNOWN[folder]
    assert abs(found.up @ found.forward) < 1e-9


def test_orientation_of_the_ict_head_rotated_scaled_and_as_points(ict_dir):
    mesh = load_mesh(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj").mesh
    found = estimate_orientation(mesh.vertices, mesh.triangles)
    assert (found.up_axis, found.forward_axis) == ("+Y", "+Z")
    # Z up, facing -Y, in millimetres, moved far away: (x, y, z) -> (x, -z, y) * 10 + offset
    rotation = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64)
    moved = mesh.vertices @ rotation.T * 10.0 + [500.0, -2000.0, 40.0]
    found = estimate_orientation(moved, mesh.triangles)
    assert (found.up_axis, found.forward_axis) == ("+Z", "-Y")
    # a point cloud: the vertices of the face region only (ICT's skin, 0..9408), noisy
    rng = np.random.default_rng(0)
    face = mesh.vertices[:9409] + rng.normal(scale=0.02, size=(9409, 3))
    found = estimate_orientation(face)
    assert (found.up_axis, found.forward_axis) == ("+Y", "+Z")


def test_info_json_on_a_target(target_file, capsys):
    assert main(["info", str(target_file("suzanne")), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["kind"] == "quads" and summary["vertices"] == 507 and summary["faces"] == 500
    assert summary["format"] == "obj"
    assert summary["parts"] == 3 and summary["holes"] >= 1
    assert summary["normals"] is True and summary["uvs"] is False and summary["colors"] is False
    assert len(summary["size"]) == 3 and summary["diagonal"] > 0
    orientation = summary["orientation"]
    assert orientation["up"] in ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
    assert 0.0 <= orientation["forward_confidence"] <= 1.0


def test_info_text_on_a_point_cloud(tmp_path, target_file, capsys):
    from faceapp.core.mesh import Mesh
    from faceapp.io.meshes import save_mesh

    mesh = load_mesh(target_file("male-head")).mesh
    path = tmp_path / "cloud.ply"
    save_mesh(Mesh.points(mesh.vertices, colors=np.full((mesh.n_vertices, 3), 0.5)), path)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "PLY, points" in out and "25905 points" in out
    assert "colours yes" in out
    assert "likely up +Y" in out and "forward +Z" in out
