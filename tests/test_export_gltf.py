"""glTF 2.0 binary export: Khronos validator, read-back with pygltflib and VTK, layout, atomicity."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest

from faceapp.core.animation import BlendshapeEvaluator
from faceapp.core.mesh import Mesh
from faceapp.errors import ExportError
from faceapp.io.export_gltf import build_glb, glb_vertex_layout, source_vertex_attribute, write_glb
from faceapp.io.obj import parse_obj
from faceapp.pipeline.export import clip_shape_weights
from tools.gltf_validator import assert_valid_gltf
from tools.ict_face import emotion_case

_COMPONENTS = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def accessor_array(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    """Decode accessor ``index`` (dense or sparse, tightly packed) into (count, width) values."""
    blob = gltf.binary_blob()
    accessor = gltf.accessors[index]
    dtype, width = _COMPONENTS[accessor.componentType], _WIDTH[accessor.type]
    if accessor.bufferView is None:
        values = np.zeros((accessor.count, width), dtype)
    else:
        view = gltf.bufferViews[accessor.bufferView]
        start = view.byteOffset + (accessor.byteOffset or 0)
        values = np.frombuffer(blob, dtype, accessor.count * width, start).reshape(accessor.count, width).copy()
    if accessor.sparse is not None:
        sparse = accessor.sparse
        index_view = gltf.bufferViews[sparse.indices.bufferView]
        indices = np.frombuffer(blob, _COMPONENTS[sparse.indices.componentType], sparse.count,
                                index_view.byteOffset + (sparse.indices.byteOffset or 0))
        value_view = gltf.bufferViews[sparse.values.bufferView]
        values[indices] = np.frombuffer(blob, dtype, sparse.count * width,
                                        value_view.byteOffset + (sparse.values.byteOffset or 0)).reshape(-1, width)
    return values


@pytest.fixture(scope="module")
def case():
    return emotion_case()


@pytest.fixture(scope="module")
def exported(case, tmp_path_factory):
    mesh, names, deltas, clips = case
    animations = {name: clip_shape_weights(clip, names) for name, clip in clips.items()}
    path = tmp_path_factory.mktemp("glb") / "face.glb"
    summary = write_glb(path, mesh, names, deltas, animations)
    return path, summary, animations


def test_glb_passes_the_khronos_validator(exported):
    path, summary, _ = exported
    report = assert_valid_gltf(path)
    info = report["info"]
    assert info["hasMorphTargets"] and info["animationCount"] == 6
    assert info["totalVertexCount"] == summary.n_vertices
    assert report["issues"]["numWarnings"] == 0


def test_glb_reads_back_with_names_animations_and_keyframes(case, exported):
    mesh, names, deltas, clips = case
    path, summary, animations = exported
    gltf = pygltflib.GLTF2().load(str(path))
    (gltf_mesh,) = gltf.meshes
    assert gltf_mesh.extras["targetNames"] == list(names)
    assert gltf_mesh.weights == [0.0] * len(names)
    primitive = gltf_mesh.primitives[0]
    assert len(primitive.targets) == len(names) == summary.n_targets
    assert [a.name for a in gltf.animations] == list(clips)
    for animation, clip in zip(gltf.animations, clips.values()):
        (sampler,) = animation.samplers
        assert sampler.interpolation == "LINEAR"
        assert animation.channels[0].target.path == "weights"
        times = accessor_array(gltf, sampler.input).ravel()
        weights = accessor_array(gltf, sampler.output).reshape(len(times), len(names))
        assert len(times) == clip.frames == 30
        assert np.allclose(times, clip.times, atol=1e-7)
        assert np.allclose(weights, animations[clip.name][1], atol=1e-7)
        assert gltf.accessors[sampler.input].min == [0.0]


def test_glb_geometry_and_morph_targets_match_the_target(case, exported):
    mesh, names, deltas, _ = case
    path, summary, _ = exported
    gltf = pygltflib.GLTF2().load(str(path))
    primitive = gltf.meshes[0].primitives[0]
    attributes = primitive.attributes
    layout = glb_vertex_layout(mesh)
    n = mesh.n_vertices
    positions = accessor_array(gltf, attributes.POSITION)
    assert len(positions) == summary.n_vertices == layout.n_vertices > n  # the ICT face has UV seams
    # the first N glb vertices are the target's, in its order; the seam copies map back
    assert np.array_equal(positions[:n], mesh.vertices.astype(np.float32))
    source = accessor_array(gltf, getattr(attributes, "_SOURCE_VERTEX")).ravel().astype(np.int64)
    assert np.array_equal(source, layout.source_vertex)
    assert np.array_equal(positions, mesh.vertices[source].astype(np.float32))
    normals = accessor_array(gltf, attributes.NORMAL)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    uv = accessor_array(gltf, attributes.TEXCOORD_0)
    # every glb corner uses the target corner's UV (V flipped for glTF)
    triangles = accessor_array(gltf, primitive.indices).reshape(-1, 3).astype(np.int64)
    corner_uv = mesh.uvs[mesh.face_uvs[mesh.triangle_corners]]
    assert np.allclose(uv[triangles][..., 0], corner_uv[..., 0], atol=1e-6)
    assert np.allclose(uv[triangles][..., 1], 1.0 - corner_uv[..., 1], atol=1e-6)
    assert np.array_equal(source[triangles], mesh.triangles)
    assert summary.n_sparse_targets > 0
    scale = np.abs(mesh.vertices).max()
    for j, target in enumerate(primitive.targets):
        decoded = accessor_array(gltf, target["POSITION"])
        assert np.abs(decoded - deltas[j][source]).max() <= 1e-6 * scale
        accessor = gltf.accessors[target["POSITION"]]
        assert np.allclose(accessor.min, decoded.min(axis=0)) and np.allclose(accessor.max, decoded.max(axis=0))


def test_a_standard_consumer_plays_the_animation(case, exported):
    """VTK's own glTF reader applies the morph animation; its frame equals faceapp's evaluation."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    mesh, names, deltas, clips = case
    path, _, animations = exported
    reader = vtk.vtkGLTFReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    assert [reader.GetAnimationName(i) for i in range(reader.GetNumberOfAnimations())] == list(clips)
    happiness = list(clips).index("happiness")
    reader.EnableAnimation(happiness)
    reader.UpdateInformation()
    frame = 12
    time = animations["happiness"][0][frame]
    reader.UpdateTimeStep(time)
    iterator = reader.GetOutput().NewIterator()
    iterator.InitTraversal()
    played = vtk_to_numpy(iterator.GetCurrentDataObject().GetPoints().GetData())
    expected = BlendshapeEvaluator(mesh.vertices, deltas).frame(animations["happiness"][1][frame])
    layout = glb_vertex_layout(mesh)
    assert np.abs(played - expected[layout.source_vertex]).max() <= 1e-5 * np.abs(mesh.vertices).max()
    assert np.abs(played - mesh.vertices[layout.source_vertex]).max() > 0.1  # it did move


def test_texture_is_embedded_and_morph_normals_validate(case, tmp_path):
    import imageio.v3 as iio

    mesh, names, deltas, _ = case
    checker = (np.indices((32, 32)).sum(axis=0) % 2 * 255).astype(np.uint8)
    image = tmp_path / "skin.png"
    iio.imwrite(image, np.dstack([checker] * 3))
    path = tmp_path / "textured.glb"
    write_glb(path, mesh, names[:3], deltas[:3], texture=image, morph_normals=True)
    report = assert_valid_gltf(path)
    assert report["info"]["hasTextures"]
    gltf = pygltflib.GLTF2().load(str(path))
    assert gltf.images[0].mimeType == "image/png"
    view = gltf.bufferViews[gltf.images[0].bufferView]
    embedded = gltf.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
    assert embedded == image.read_bytes()
    assert gltf.materials[0].pbrMetallicRoughness.baseColorTexture.index == 0
    assert "NORMAL" in gltf.meshes[0].primitives[0].targets[0]
    with pytest.raises(ExportError, match="only PNG or JPEG"):
        write_glb(tmp_path / "x.glb", mesh, names[:1], deltas[:1], texture=tmp_path / "skin.bmp")


def test_quad_mesh_without_uvs_keeps_its_vertices(target_file, tmp_path):
    from faceapp.io.meshes import load_mesh

    mesh = load_mesh(target_file("suzanne")).mesh
    mesh = Mesh(vertices=mesh.vertices, face_vertices=mesh.face_vertices, face_offsets=mesh.face_offsets)
    assert mesh.kind == "quads"
    rng = np.random.default_rng(4)
    deltas = np.zeros((2, mesh.n_vertices, 3))
    deltas[0, :50] = rng.normal(scale=0.01, size=(50, 3))
    deltas[1] = rng.normal(scale=0.01, size=(mesh.n_vertices, 3))
    animation = {"wobble": (np.arange(5) / 10, rng.uniform(0, 1, (5, 2)))}
    path = tmp_path / "suzanne.glb"
    summary = write_glb(path, mesh, ["some", "all"], deltas, animation)
    assert summary.n_vertices == mesh.n_vertices
    assert summary.n_triangles == len(mesh.triangles)
    assert summary.n_sparse_targets == 1  # 50 of 507 vertices move: sparse; all move: dense
    assert_valid_gltf(path)
    gltf = pygltflib.GLTF2().load(str(path))
    assert not hasattr(gltf.meshes[0].primitives[0].attributes, "_SOURCE_VERTEX") or \
        getattr(gltf.meshes[0].primitives[0].attributes, "_SOURCE_VERTEX") is None


def test_point_cloud_becomes_a_points_primitive(case, tmp_path):
    mesh, names, deltas, _ = case
    cloud = Mesh.points(mesh.vertices[::7])
    path = tmp_path / "cloud.glb"
    write_glb(path, cloud, names[:2], deltas[:2, ::7], {"clip": (np.arange(3) / 24, np.ones((3, 2)) * 0.5)})
    assert_valid_gltf(path)
    gltf = pygltflib.GLTF2().load(str(path))
    assert gltf.meshes[0].primitives[0].mode == 0 and gltf.meshes[0].primitives[0].indices is None


def test_vertex_layout_splits_only_at_seams():
    # two triangles sharing an edge; vertex 1 has two UVs (a seam), vertex 2 one
    mesh = Mesh(vertices=np.eye(4, 3), face_vertices=[0, 1, 2, 2, 1, 3], face_offsets=[0, 3, 6],
                uvs=np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, 0.5]]), face_uvs=[0, 1, 2, 2, 4, 3])
    layout = glb_vertex_layout(mesh)
    assert layout.n_vertices == 5
    assert np.array_equal(layout.source_vertex, [0, 1, 2, 3, 1])
    assert np.array_equal(layout.uv_index, [0, 1, 2, 3, 4])
    assert np.array_equal(layout.triangles, [[0, 1, 2], [2, 4, 3]])


def test_glb_export_is_atomic(case, tmp_path, monkeypatch):
    mesh, names, deltas, _ = case
    path = tmp_path / "face.glb"
    path.write_bytes(b"the previous export")

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("faceapp.io.atomic.os.replace", fail)
    with pytest.raises(ExportError, match="No space left on device"):
        write_glb(path, mesh, names[:2], deltas[:2])
    assert path.read_bytes() == b"the previous export"
    assert [p.name for p in tmp_path.iterdir()] == ["face.glb"]


def test_bad_input_is_refused(case, tmp_path):
    mesh, names, deltas, _ = case
    with pytest.raises(ValueError, match="deltas must have shape"):
        build_glb(mesh, names, deltas[:2])
    with pytest.raises(ExportError, match="unique"):
        build_glb(mesh, ["a", "a"], deltas[:2])
    with pytest.raises(ExportError, match="increasing"):
        build_glb(mesh, names[:1], deltas[:1], {"bad": (np.array([0.0, 0.0]), np.zeros((2, 1)))})
    with pytest.raises(ExportError, match="does not exist"):
        write_glb(tmp_path / "missing" / "x.glb", mesh, names[:1], deltas[:1])


def test_file_normals_are_kept(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nvn 0 0.6 0.8\nf 1//1 2//1 3//2\n"
    mesh, _ = parse_obj(text)
    path = tmp_path / "n.glb"
    write_glb(path, mesh, ["s"], np.ones((1, 3, 3)) * 0.1)
    assert_valid_gltf(path)
    gltf = pygltflib.GLTF2().load(str(path))
    normals = accessor_array(gltf, gltf.meshes[0].primitives[0].attributes.NORMAL)
    assert np.allclose(normals, [[0, 0, 1], [0, 0, 1], [0, 0.6, 0.8]], atol=1e-6)


def test_source_vertex_attribute_stays_exact_for_huge_targets():
    small, kind = source_vertex_attribute(np.array([0, 5, 2 ** 24 - 1]))
    assert kind == "SCALAR" and small.dtype == np.float32 and small[-1] == 2 ** 24 - 1
    indices = np.array([0, 70_000, 2 ** 24 + 3, 300_000_000])
    big, kind = source_vertex_attribute(indices)
    assert kind == "VEC2" and big.dtype == np.uint16
    assert np.array_equal(big[:, 0].astype(np.int64) + (big[:, 1].astype(np.int64) << 16), indices)
