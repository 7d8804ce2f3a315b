"""export_animation: every format in one all-or-nothing job, progress, cancellation, both modes."""

from __future__ import annotations

import json

import numpy as np
import pygltflib
import pytest

from faceapp.core.mesh import Mesh
from faceapp.errors import ExportCancelled, ExportError
from faceapp.io.export_video import read_video_properties
from faceapp.io.obj import parse_obj
from faceapp.io.template import load_template
from faceapp.pipeline.export import EXPORT_FORMATS, export_animation
from tools.gltf_validator import assert_valid_gltf
from tools.ict_face import emotion_case


@pytest.fixture(scope="module")
def case():
    mesh, names, deltas, clips = emotion_case()
    return mesh, names, deltas, {n: clips[n] for n in ("happiness", "anger")}


def _snapshot(folder):
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


def test_all_formats_in_one_job(case, tmp_path):
    mesh, names, deltas, clips = case
    out = tmp_path / "out"
    fractions = []
    result = export_animation(mesh, names, deltas, clips, out, EXPORT_FORMATS, fps=12, frames=5,
                              progress=lambda f, m: fractions.append(f), front=(0, 0, 1), video_size=(96, 96))
    assert sorted(p.name for p in out.iterdir()) == ["curves", "face.glb", "frames", "shapes", "video"]
    assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    # glb: six... here two clips of five keyframes, one morph target per shape
    assert_valid_gltf(out / "face.glb")
    gltf = pygltflib.GLTF2().load(str(out / "face.glb"))
    assert gltf.meshes[0].extras["targetNames"] == list(names)
    assert [a.name for a in gltf.animations] == ["happiness", "anger"]
    assert all(gltf.accessors[a.samplers[0].input].count == 5 for a in gltf.animations)
    # frames: 5 per clip in OBJ and PLY, the target's vertex order
    for clip in clips:
        files = sorted(p.name for p in (out / "frames" / clip).iterdir())
        assert len([f for f in files if f.endswith(".obj")]) == 5 and len([f for f in files if f.endswith(".ply")]) == 5
        first, _ = parse_obj((out / "frames" / clip / "frame_0001.obj").read_text())
        assert np.allclose(first.vertices, mesh.vertices, atol=1e-5)  # clips start from neutral
        assert read_video_properties(out / "video" / f"{clip}.mp4") == (5, 12.0)
    document = json.loads((out / "curves" / "curves.json").read_text())
    assert list(document["samples"]) == ["happiness", "anger"]
    assert document["samples"]["anger"]["fps"] == 12
    assert set(result.files) == set(EXPORT_FORMATS)
    smile = parse_obj((out / "shapes" / "mouthSmile_L.obj").read_text())[0]
    assert np.allclose(smile.vertices, mesh.vertices + deltas[names.index("mouthSmile_L")], atol=1e-9)
    assert len(result.files["shapes"]) == 2 * len(names)  # OBJ and PLY
    assert all(path.exists() for paths in result.files.values() for path in paths)
    assert result.details["glb"]["animations"] == ["happiness", "anger"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")], "staging left behind"


def test_cancel_and_failure_leave_out_dir_untouched(case, tmp_path):
    mesh, names, deltas, clips = case
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    (out / "face.glb").write_bytes(b"older export")
    (out / "frames").mkdir()
    (out / "frames" / "old.obj").write_text("v 0 0 0\n")
    before = _snapshot(out)
    state = {"fraction": 0.0}

    def progress(fraction, message):
        state["fraction"] = fraction

    with pytest.raises(ExportCancelled):
        export_animation(mesh, names, deltas, clips, out, ("glb", "frames", "curves"), frames=4,
                         progress=progress, cancel=lambda: state["fraction"] > 0.6)
    assert 0.6 < state["fraction"] < 1.0
    assert _snapshot(out) == before
    # a failure after the glb and the frames are done: nothing of them appears either
    with pytest.raises(ExportError, match="too small"):
        export_animation(mesh, names, deltas, clips, out, ("glb", "frames", "video"), frames=3, video_size=(4, 4))
    assert _snapshot(out) == before


def test_direct_mode_with_a_linear_transfer_matches_indirect(tmp_path):
    template = load_template()
    coarse = template.coarse
    neutral = template.upsample @ coarse.neutral
    dense_mesh = Mesh.from_triangles(neutral, template.dense.triangles)
    upsample = template.upsample

    def frame_transfer(source):
        return upsample @ np.asarray(source, np.float64)

    source_deltas = coarse.deviations.astype(np.float64)
    target_deltas = np.stack([frame_transfer(d) for d in source_deltas])
    clips = {"surprise": emotion_case()[3]["surprise"]}
    indirect = export_animation(dense_mesh, coarse.shape_names, target_deltas, clips, tmp_path / "indirect",
                                ("glb", "frames"), frames=6, frame_formats=("obj",))
    direct = export_animation(dense_mesh, coarse.shape_names, None, clips, tmp_path / "direct", ("glb", "frames"),
                              frames=6, frame_formats=("obj",), mode="direct", source_deltas=source_deltas,
                              frame_transfer=frame_transfer)
    for a, b in zip(indirect.files["frames"], direct.files["frames"]):
        va = parse_obj(a.read_text())[0].vertices
        vb = parse_obj(b.read_text())[0].vertices
        assert np.abs(va - vb).max() < 1e-5
    assert_valid_gltf(direct.files["glb"][0])
    gltf = pygltflib.GLTF2().load(str(direct.files["glb"][0]))
    assert gltf.meshes[0].extras["targetNames"] == [f"surprise/frame_{i:04d}" for i in range(1, 7)]
    assert direct.details["glb"]["morph_targets"] == 6
    with pytest.raises(ExportError, match="needs the source deltas"):
        export_animation(dense_mesh, coarse.shape_names, None, clips, tmp_path / "x", ("glb",), mode="direct")
    with pytest.raises(ExportError, match="animation mode"):
        export_animation(dense_mesh, coarse.shape_names, target_deltas, clips, tmp_path / "x", ("glb",), mode="magic")
    with pytest.raises(ExportError, match="export formats must be among"):
        export_animation(dense_mesh, coarse.shape_names, target_deltas, clips, tmp_path / "x", ("fbx",))
