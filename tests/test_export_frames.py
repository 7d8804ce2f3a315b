"""Per-frame OBJ/PLY sequences: exact round trip in the target's own order, manifest, atomicity."""

from __future__ import annotations

import json

import numpy as np
import pytest

from faceapp.core.animation import BlendshapeEvaluator
from faceapp.core.mesh import Mesh
from faceapp.errors import ExportCancelled, ExportError
from faceapp.io.export_frames import frame_file_name, write_frames
from faceapp.io.meshes import load_mesh
from faceapp.io.obj import parse_obj
from faceapp.pipeline.export import clip_shape_weights
from tools.ict_face import emotion_case


@pytest.fixture(scope="module")
def animated():
    mesh, names, deltas, clips = emotion_case(narrow=True)
    clip = clips["disgust"].with_timing(frames=8, fps=12)
    _, weights = clip_shape_weights(clip, names)
    frames = BlendshapeEvaluator(mesh.vertices, deltas).frames(weights)
    return mesh, frames


def test_obj_and_ply_frames_round_trip_in_the_target_order(animated, tmp_path):
    mesh, frames = animated
    folder = tmp_path / "disgust"
    written = write_frames(folder, mesh, frames, formats=("obj", "ply"), fps=12)
    assert [p.name for p in written[:4]] == ["frame_0001.obj", "frame_0001.ply", "frame_0002.obj", "frame_0002.ply"]
    assert len(written) == 2 * len(frames)
    moved = 0
    for i, frame in enumerate(frames):
        obj, _ = parse_obj((folder / frame_file_name(i, "obj", len(frames))).read_text())
        assert obj.n_vertices == mesh.n_vertices
        assert np.array_equal(obj.vertices.astype(np.float32), frame)       # exact, same order
        assert np.array_equal(obj.face_vertices, mesh.face_vertices)        # same polygons
        assert np.array_equal(obj.face_offsets, mesh.face_offsets)
        assert np.array_equal(obj.face_uvs, mesh.face_uvs) and np.array_equal(obj.uvs, mesh.uvs)
        assert np.array_equal(np.array(obj.material_names)[obj.face_materials],
                              np.array(mesh.material_names)[mesh.face_materials])
        assert obj.normals is None  # the neutral's normals would be wrong on a deformed frame
        ply = load_mesh(folder / frame_file_name(i, "ply", len(frames))).mesh
        assert np.array_equal(ply.vertices, frame.astype(np.float64))
        assert np.array_equal(ply.face_vertices, mesh.face_vertices)
        moved = max(moved, float(np.abs(frame - mesh.vertices).max()))
    assert moved > 0.1  # the sequence really animates


def test_manifest_lists_files_and_times(animated, tmp_path):
    mesh, frames = animated
    write_frames(tmp_path / "seq", mesh, frames, formats=("obj",), fps=12, metadata={"clip": "disgust"})
    manifest = json.loads((tmp_path / "seq" / "manifest.json").read_text())
    assert manifest["frames"] == len(frames) and manifest["fps"] == 12
    assert manifest["files"][0] == ["frame_0001.obj"]
    assert manifest["times"] == pytest.approx(list(np.arange(len(frames)) / 12))
    assert manifest["metadata"] == {"clip": "disgust"} and manifest["vertices"] == mesh.n_vertices


def test_point_cloud_and_lazy_frames(tmp_path):
    cloud = Mesh.points(np.random.default_rng(5).normal(size=(40, 3)))
    frames = (cloud.vertices + 0.01 * i for i in range(3))  # a generator: count is given
    written = write_frames(tmp_path / "cloud", cloud, frames, count=3, formats=("ply", "obj"))
    assert len(written) == 6
    back = load_mesh(tmp_path / "cloud" / "frame_0003.ply").mesh
    assert back.is_points and np.allclose(back.vertices, cloud.vertices + 0.02)


def _pre_existing(folder):
    folder.mkdir()
    (folder / "frame_0001.obj").write_text("old frame\n")
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_a_failure_mid_export_leaves_the_destination_untouched(animated, tmp_path):
    mesh, frames = animated
    folder = tmp_path / "happiness"
    before = _pre_existing(folder)

    def failing():
        yield frames[0]
        yield frames[1]
        raise RuntimeError("the transfer crashed")

    with pytest.raises(RuntimeError, match="the transfer crashed"):
        write_frames(folder, mesh, failing(), count=len(frames))
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["happiness"], "temporary folders were left behind"


def test_cancelling_leaves_the_destination_untouched(animated, tmp_path):
    mesh, frames = animated
    folder = tmp_path / "happiness"
    before = _pre_existing(folder)
    seen = []

    def progress(done, total, message):
        seen.append(done)

    with pytest.raises(ExportCancelled):
        write_frames(folder, mesh, frames, progress=progress, cancel=lambda: len(seen) >= 3)
    assert seen == [1, 2, 3]
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["happiness"]


def test_a_successful_export_replaces_the_old_sequence(animated, tmp_path):
    mesh, frames = animated
    folder = tmp_path / "happiness"
    _pre_existing(folder)
    (folder / "frame_0099.obj").write_text("stale\n")
    write_frames(folder, mesh, frames[:2], formats=("obj",))
    assert sorted(p.name for p in folder.iterdir()) == ["frame_0001.obj", "frame_0002.obj", "manifest.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["happiness"]


def test_bad_requests(animated, tmp_path):
    mesh, frames = animated
    with pytest.raises(ExportError, match="frame formats must be among obj, ply"):
        write_frames(tmp_path / "x", mesh, frames, formats=("fbx",))
    with pytest.raises(ExportError, match="frame 1 has shape"):
        write_frames(tmp_path / "x", mesh, [frames[0][:10]], count=1)
    with pytest.raises(ExportError, match="does not exist"):
        write_frames(tmp_path / "no" / "x", mesh, frames)
    assert frame_file_name(0, "obj", 12000) == "frame_00001.obj"


def test_shapes_export(animated, tmp_path):
    from faceapp.io.export_frames import write_shapes

    mesh, frames = animated
    deltas = np.stack([frames[3] - mesh.vertices, frames[5] - mesh.vertices])
    written = write_shapes(tmp_path / "shapes", mesh, ["AU9", "AU10"], deltas, formats=("obj", "ply"))
    assert sorted(p.name for p in written) == ["AU10.obj", "AU10.ply", "AU9.obj", "AU9.ply"]
    back = load_mesh(tmp_path / "shapes" / "AU10.ply").mesh
    assert np.allclose(back.vertices, mesh.vertices + deltas[1], atol=1e-12)
    manifest = json.loads((tmp_path / "shapes" / "manifest.json").read_text())
    assert manifest["shapes"]["AU9"] == ["AU9.obj", "AU9.ply"]
    with pytest.raises(ExportError, match="same file name"):
        write_shapes(tmp_path / "x", mesh, ["a/b", "a_b"], deltas)
    with pytest.raises(ExportError, match="shape deltas have shape"):
        write_shapes(tmp_path / "x", mesh, ["a"], deltas)
