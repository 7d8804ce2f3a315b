"""Mesh I/O: every shared target and ICT mesh loads with the documented counts and round-trips
through every writer that can hold it; format-specific features (PLY point clouds with colours,
quad/n-gon and multi-group OBJ, glTF made with pygltflib, VTK files written by pyvista)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from faceapp.core.mesh import Mesh
from faceapp.io.meshes import LoadedMesh, load_mesh, save_mesh

# folder -> (vertices, faces) from ../shared/data/README.md
TARGET_COUNTS = {
    "old-man-max": (5272, 10540),
    "demosthenes": (8394, 16719),
    "nefertiti": (49971, 99938),
    "male-head": (25905, 51712),
    "walt-head": (8146, 16160),
    "brucewick": (1431, 2858),
    "suzanne": (507, 500),
    "mediapipe-canonical": (468, 898),
}


@pytest.fixture(scope="module")
def ict_neutral(ict_dir) -> LoadedMesh:
    return load_mesh(ict_dir / "FaceXModel" / "generic_neutral_mesh.obj")


def corner_uvs(mesh: Mesh) -> np.ndarray:
    """(k, 2) UV of every face corner (NaN where a corner has none)."""
    return np.where((mesh.face_uvs >= 0)[:, None], mesh.uvs[np.maximum(mesh.face_uvs, 0)], np.nan)


def assert_same_topology(a: Mesh, b: Mesh) -> None:
    np.testing.assert_array_equal(a.face_offsets, b.face_offsets)
    np.testing.assert_array_equal(a.face_vertices, b.face_vertices)


# ---------------------------------------------------------------------------- shared files

@pytest.mark.parametrize("folder", sorted(TARGET_COUNTS))
def test_target_loads_with_documented_counts(folder, target_file):
    loaded = load_mesh(target_file(folder))
    vertices, faces = TARGET_COUNTS[folder]
    assert loaded.format == "obj"
    assert loaded.mesh.n_vertices == vertices
    assert loaded.mesh.n_faces == faces
    assert not any("dropped" in w for w in loaded.warnings)
    assert np.isfinite(loaded.mesh.vertices).all()


def test_ict_neutral_counts(ict_neutral):
    mesh = ict_neutral.mesh
    assert (mesh.n_vertices, mesh.n_faces) == (26719, 26384)
    assert np.count_nonzero(mesh.face_sizes == 4) == 25836
    assert np.count_nonzero(mesh.face_sizes == 3) == 548
    assert mesh.kind == "quads"
    assert mesh.uvs.shape == (28911, 2)
    assert mesh.n_components == 56
    assert len(mesh.material_names) == 12


@pytest.mark.parametrize("shape", ["mouthSmile_L", "jawOpen", "eyeBlink_R", "identity000"])
def test_ict_shapes_share_the_neutral_vertex_order(shape, ict_dir, ict_neutral):
    loaded = load_mesh(ict_dir / "FaceXModel" / f"{shape}.obj")
    assert loaded.mesh.n_vertices == ict_neutral.mesh.n_vertices
    assert_same_topology(loaded.mesh, ict_neutral.mesh)
    deviation = np.linalg.norm(loaded.mesh.vertices - ict_neutral.mesh.vertices, axis=1)
    assert deviation.max() > 0.05  # a visible expression / identity change (cm)
    assert np.median(deviation) < deviation.max()  # not a rigid shift of everything


# every format that keeps vertices and polygons exactly
EXACT_FORMATS = [("obj", {}), ("ply", {"binary": True}), ("ply", {"binary": False}), ("off", {}),
                 ("vtk", {"binary": True}), ("vtk", {"binary": False}), ("vtp", {})]


def _round_trip_files(target_file, ict_dir):
    files = {folder: target_file(folder) for folder in TARGET_COUNTS}
    files["ict-neutral"] = ict_dir / "FaceXModel" / "generic_neutral_mesh.obj"
    return files


BIG_TARGETS = {"nefertiti", "male-head"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in BIG_TARGETS else n
                                  for n in sorted(TARGET_COUNTS) + ["ict-neutral"]])
def test_round_trip_through_every_writer(name, target_file, ict_dir, tmp_path):
    source = load_mesh(_round_trip_files(target_file, ict_dir)[name]).mesh
    for fmt, options in EXACT_FORMATS:
        path = tmp_path / f"copy.{fmt}"
        save_mesh(source, path, **options)
        back = load_mesh(path)
        assert back.format == fmt
        np.testing.assert_array_equal(back.mesh.vertices, source.vertices, err_msg=f"{fmt} {options}")
        assert_same_topology(back.mesh, source)
        if fmt in ("obj", "ply") and source.face_uvs is not None:
            tolerance = 0 if fmt == "obj" else 1e-6  # PLY texcoords are 32-bit floats
            np.testing.assert_allclose(corner_uvs(back.mesh), corner_uvs(source), atol=tolerance, rtol=0)
    # glTF and STL hold triangles in 32-bit floats
    scale = np.abs(source.vertices).max()
    for fmt in ("glb", "gltf"):
        path = tmp_path / f"copy.{fmt}"
        warnings = save_mesh(source, path)
        assert any("32-bit" in w for w in warnings)
        back = load_mesh(path).mesh
        np.testing.assert_allclose(back.vertices, source.vertices, atol=1e-6 * scale, rtol=0)
        np.testing.assert_array_equal(back.triangles, source.triangles)
    path = tmp_path / "copy.stl"
    save_mesh(source, path)
    back = load_mesh(path)
    assert any("merged" in w for w in back.warnings)
    # the same triangles, corner by corner, up to float32 rounding
    np.testing.assert_allclose(back.mesh.vertices[back.mesh.triangles], source.vertices[source.triangles],
                               atol=1e-6 * scale, rtol=0)


def test_obj_round_trip_keeps_groups_materials_and_uvs(ict_neutral, tmp_path):
    source = ict_neutral.mesh
    path = tmp_path / "ict.obj"
    save_mesh(source, path)
    back = load_mesh(path).mesh
    assert back.material_names == source.material_names
    np.testing.assert_array_equal(back.face_materials, source.face_materials)
    np.testing.assert_array_equal(back.face_uvs, source.face_uvs)
    np.testing.assert_array_equal(back.uvs, source.uvs)


# ---------------------------------------------------------------------------- OBJ specifics

def test_quad_and_ngon_obj_with_groups_and_materials(make_file):
    text = """# a quad, a pentagon and a triangle in two groups
mtllib shapes.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0.5 0
v 1.5 1.5 0
v 0.5 2 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
g first
usemtl red
f 1/1 2/2 3/3 4/4
g second
usemtl blue
f 2/1 5/2 6/3 3/4 -4/1
usemtl red
f 4 3 7
"""
    loaded = load_mesh(make_file("shapes.obj", text))
    mesh = loaded.mesh
    assert mesh.n_vertices == 7
    np.testing.assert_array_equal(mesh.face_sizes, [4, 5, 3])
    assert mesh.kind == "polygons"
    np.testing.assert_array_equal(mesh.polygon(1), [1, 4, 5, 2, 3])  # -4 is the 4th vertex
    assert mesh.group_names == ("first", "second")
    np.testing.assert_array_equal(mesh.face_groups, [0, 1, 1])
    assert mesh.material_names == ("red", "blue")
    np.testing.assert_array_equal(mesh.face_materials, [0, 1, 0])
    np.testing.assert_array_equal(mesh.face_uvs, [0, 1, 2, 3, 0, 1, 2, 3, 0, -1, -1, -1])
    assert mesh.material_library == "shapes.mtl"
    assert any("material library" in w for w in loaded.warnings)  # shapes.mtl is not there


def test_obj_texture_from_material_library(make_file):
    make_file("skin.mtl", "newmtl skin\nKd 1 1 1\nmap_Kd -s 1 1 1 textures/skin.png\n")
    path = make_file("face.obj", "mtllib skin.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl skin\nf 1/1 2/1 3/1\n")
    loaded = load_mesh(path)
    assert loaded.mesh.texture_path.endswith("textures/skin.png")
    assert any("texture image" in w for w in loaded.warnings)


def test_obj_vertex_colours_and_point_cloud(make_file):
    mesh = load_mesh(make_file("cloud.obj", "v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\n")).mesh
    assert mesh.is_points and mesh.kind == "points"
    np.testing.assert_allclose(mesh.colors, np.eye(3))


def test_obj_latin1_and_utf16_text(make_file):
    body = "# caf\u00e9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    latin = load_mesh(make_file("latin.obj", body.encode("latin-1")))
    assert latin.mesh.n_faces == 1 and any("Latin-1" in w for w in latin.warnings)
    utf16 = load_mesh(make_file("utf16.obj", body.encode("utf-16")))
    assert utf16.mesh.n_faces == 1 and any("UTF-16" in w for w in utf16.warnings)


# ---------------------------------------------------------------------------- PLY specifics

def _cloud(n=500, seed=3):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * [8.0, 11.0, 6.0]
    colors = rng.integers(0, 256, size=(n, 3)) / 255.0
    return Mesh.points(points, colors=colors)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_point_cloud_with_colours(binary, tmp_path):
    cloud = _cloud()
    path = tmp_path / "cloud.ply"
    save_mesh(cloud, path, binary=binary)
    back = load_mesh(path).mesh
    assert back.is_points and back.n_vertices == 500
    np.testing.assert_array_equal(back.vertices, cloud.vertices)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-12)


def test_ply_big_endian_float_cloud_with_alpha_and_normals(make_file):
    rng = np.random.default_rng(0)
    n = 50
    rows = np.zeros(n, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("nx", ">f4"), ("ny", ">f4"), ("nz", ">f4"),
                              ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    for c in ("x", "y", "z"):
        rows[c] = rng.normal(size=n)
    rows["nz"] = 1.0
    rows["red"], rows["alpha"] = 255, 128
    header = ("ply\nformat binary_big_endian 1.0\ncomment made by hand\nelement vertex 50\n"
              + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
              + "".join(f"property uchar {c}\n" for c in ("red", "green", "blue", "alpha")) + "end_header\n")
    mesh = load_mesh(make_file("be.ply", header.encode() + rows.tobytes())).mesh
    np.testing.assert_array_equal(mesh.vertices[:, 0], rows["x"].astype(np.float64))
    assert mesh.colors.shape == (50, 4)
    np.testing.assert_allclose(mesh.colors[:, 0], 1.0)
    np.testing.assert_allclose(mesh.colors[:, 3], 128 / 255)
    np.testing.assert_allclose(mesh.vertex_normals[:, 2], 1.0)


def test_ply_mixed_polygons_binary_reads_row_by_row(make_file):
    faces = [[0, 1, 2], [0, 2, 3, 4], [1, 2, 3], [0, 1, 2, 3, 4, 5]]
    body = np.random.default_rng(1).normal(size=(6, 3)).astype("<f4").tobytes()
    for face in faces:
        body += struct.pack("<B", len(face)) + struct.pack(f"<{len(face)}i", *face)
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 6\nproperty float x\nproperty float y\n"
              "property float z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n")
    mesh = load_mesh(make_file("mixed.ply", header.encode() + body)).mesh
    np.testing.assert_array_equal(mesh.face_sizes, [3, 4, 3, 6])
    np.testing.assert_array_equal(mesh.face_vertices, np.concatenate(faces))


def test_ply_per_vertex_uvs_and_texture_comment(make_file):
    text = ("ply\nformat ascii 1.0\ncomment TextureFile skin.png\nelement vertex 3\nproperty float x\n"
            "property float y\nproperty float z\nproperty float s\nproperty float t\nelement face 1\n"
            "property list uchar int vertex_indices\nend_header\n0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 1\n3 0 1 2\n")
    mesh = load_mesh(make_file("uv.ply", text)).mesh
    np.testing.assert_allclose(corner_uvs(mesh), [[0, 0], [1, 0], [0, 1]])
    assert mesh.texture_path.endswith("skin.png")


# ---------------------------------------------------------------------------- OFF, STL specifics

def test_coff_with_colours_and_face_colours(make_file):
    text = ("COFF\n# comment\n4 2 5\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n0 1 0 255 255 255 255\n"
            "3 0 1 2 1 0 0\n3 0 2 3\n")
    mesh = load_mesh(make_file("c.off", text)).mesh
    assert mesh.n_faces == 2
    np.testing.assert_allclose(mesh.colors[1], [0, 1, 0, 1])


def test_noff_normals_and_counts_on_the_keyword_line(make_file):
    mesh = load_mesh(make_file("n.off", "NOFF 3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n")).mesh
    np.testing.assert_allclose(mesh.vertex_normals[:, 2], 1.0)


@pytest.mark.parametrize("binary", [True, False])
def test_stl_merges_coincident_corners(binary, tmp_path, target_file):
    source = load_mesh(target_file("brucewick")).mesh
    path = tmp_path / "b.stl"
    save_mesh(source, path, binary=binary)
    loaded = load_mesh(path)
    assert loaded.mesh.n_vertices == source.n_vertices
    assert loaded.mesh.n_faces == source.n_faces
    assert "merged 8574 STL triangle corners into 1431 shared vertices" in loaded.warnings


def test_binary_stl_whose_header_starts_with_solid(tmp_path):
    mesh = Mesh.from_triangles([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    path = tmp_path / "solid.stl"
    save_mesh(mesh, path)
    data = bytearray(path.read_bytes())
    data[:5] = b"solid"
    path.write_bytes(bytes(data))
    assert load_mesh(path).mesh.n_faces == 1


# ---------------------------------------------------------------------------- glTF from pygltflib

def _gltf_two_nodes(tmp_path, binary: bool):
    """Two nodes (translated; rotated + scaled child) with an indexed and a strip primitive."""
    import pygltflib

    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    color = np.array([[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 255, 255]], dtype=np.uint8)
    indices = np.array([0, 1, 2, 0, 2, 3], dtype=np.uint16)
    strip = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0]], dtype=np.float32)
    blobs = [quad.tobytes(), uv.tobytes(), color.tobytes(), indices.tobytes(), strip.tobytes()]
    views, offset = [], 0
    for blob in blobs:
        views.append(pygltflib.BufferView(buffer=0, byteOffset=offset, byteLength=len(blob)))
        offset += len(blob) + (-len(blob)) % 4
    data = b"".join(blob + b"\0" * ((-len(blob)) % 4) for blob in blobs)
    accessors = [
        pygltflib.Accessor(bufferView=0, componentType=pygltflib.FLOAT, count=4, type=pygltflib.VEC3,
                           min=[0, 0, 0], max=[1, 1, 0]),
        pygltflib.Accessor(bufferView=1, componentType=pygltflib.FLOAT, count=4, type=pygltflib.VEC2),
        pygltflib.Accessor(bufferView=2, componentType=pygltflib.UNSIGNED_BYTE, count=4, type=pygltflib.VEC4,
                           normalized=True),
        pygltflib.Accessor(bufferView=3, componentType=pygltflib.UNSIGNED_SHORT, count=6, type=pygltflib.SCALAR),
        pygltflib.Accessor(bufferView=4, componentType=pygltflib.FLOAT, count=5, type=pygltflib.VEC3,
                           min=[0, 0, 0], max=[2, 1, 0]),
    ]
    quad_mesh = pygltflib.Mesh(name="quad", primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=0, TEXCOORD_0=1, COLOR_0=2), indices=3, mode=pygltflib.TRIANGLES)])
    strip_mesh = pygltflib.Mesh(name="strip", primitives=[pygltflib.Primitive(
        attributes=pygltflib.Attributes(POSITION=4), mode=pygltflib.TRIANGLE_STRIP)])
    s = np.sqrt(0.5)
    nodes = [pygltflib.Node(name="root", mesh=0, translation=[10, 0, 0], children=[1]),
             pygltflib.Node(name="child", mesh=1, rotation=[0, 0, s, s], scale=[2, 2, 2])]  # 90 deg about z
    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), scene=0, scenes=[pygltflib.Scene(nodes=[0])],
                           nodes=nodes, meshes=[quad_mesh, strip_mesh], accessors=accessors, bufferViews=views,
                           buffers=[pygltflib.Buffer(byteLength=len(data))])
    if binary:
        gltf.set_binary_blob(data)
        path = tmp_path / "two.glb"
        gltf.save_binary(str(path))
    else:
        (tmp_path / "two.bin").write_bytes(data)
        gltf.buffers[0].uri = "two.bin"
        path = tmp_path / "two.gltf"
        gltf.save_json(str(path))
    return path, quad, strip


@pytest.mark.parametrize("binary", [True, False])
def test_gltf_made_with_pygltflib(binary, tmp_path):
    path, quad, strip = _gltf_two_nodes(tmp_path, binary)
    loaded = load_mesh(path)
    mesh = loaded.mesh
    assert loaded.format == ("glb" if binary else "gltf")
    assert mesh.n_vertices == 9
    np.testing.assert_allclose(mesh.vertices[:4], quad + [10, 0, 0], atol=1e-6)
    rotated = np.stack([-strip[:, 1], strip[:, 0], strip[:, 2]], axis=1) * 2 + [10, 0, 0]
    np.testing.assert_allclose(mesh.vertices[4:], rotated, atol=1e-6)
    np.testing.assert_array_equal(mesh.triangles[:2], [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(mesh.triangles[2:], [[4, 5, 6], [6, 5, 7], [6, 7, 8]])  # strip winding
    np.testing.assert_allclose(corner_uvs(mesh)[:3], [[0, 1], [1, 1], [1, 0]])  # v flipped to OBJ convention
    assert np.isnan(corner_uvs(mesh)[6:]).all()
    np.testing.assert_allclose(mesh.colors[:4, :3], [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    np.testing.assert_allclose(mesh.colors[4:], 1.0)
    assert mesh.group_names == ("root", "child")


def test_glb_point_cloud_round_trip(tmp_path):
    cloud = _cloud(200)
    path = tmp_path / "cloud.glb"
    save_mesh(cloud, path)
    back = load_mesh(path).mesh
    assert back.is_points
    np.testing.assert_allclose(back.vertices, cloud.vertices, atol=1e-5)
    np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-6)


# ---------------------------------------------------------------------------- VTK from pyvista

def _pyvista_mesh():
    import pyvista as pv

    points = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0.5, 0], [0.5, 2, 0.3]], dtype=np.float64)
    faces = np.concatenate([[4, 0, 1, 2, 3], [3, 1, 4, 2], [4, 3, 2, 4, 5]])
    mesh = pv.PolyData(points, faces)
    mesh.point_data["RGB"] = (np.arange(18).reshape(6, 3) * 10).astype(np.uint8)
    mesh.active_texture_coordinates = points[:, :2] / 2
    return mesh


@pytest.mark.parametrize("suffix,binary", [(".vtk", True), (".vtk", False), (".vtp", True), (".vtp", False)])
def test_vtk_files_written_by_pyvista(suffix, binary, tmp_path):
    source = _pyvista_mesh()
    path = tmp_path / f"pv{suffix}"
    source.save(path, binary=binary)
    mesh = load_mesh(path).mesh
    np.testing.assert_array_equal(mesh.vertices, source.points)
    np.testing.assert_array_equal(mesh.face_sizes, [4, 3, 4])
    np.testing.assert_array_equal(mesh.face_vertices, [0, 1, 2, 3, 1, 4, 2, 3, 2, 4, 5])
    np.testing.assert_allclose(mesh.colors * 255, source.point_data["RGB"], atol=1e-3)
    np.testing.assert_allclose(corner_uvs(mesh), (source.points[:, :2] / 2)[mesh.face_vertices], atol=1e-6)


def test_legacy_vtk_version_4_and_unstructured_grid(tmp_path):
    import pyvista as pv
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter

    source = _pyvista_mesh()
    for binary in (True, False):
        writer = vtkPolyDataWriter()
        writer.SetFileVersion(42)
        writer.SetInputData(source)
        path = tmp_path / f"v42-{binary}.vtk"
        writer.SetFileName(str(path))
        writer.SetFileTypeToBinary() if binary else writer.SetFileTypeToASCII()
        writer.Write()
        assert path.read_bytes().startswith(b"# vtk DataFile Version 4.2")
        mesh = load_mesh(path).mesh
        np.testing.assert_array_equal(mesh.face_vertices, [0, 1, 2, 3, 1, 4, 2, 3, 2, 4, 5])
    grid = source.cast_to_unstructured_grid()
    grid.save(tmp_path / "grid.vtk")
    mesh = load_mesh(tmp_path / "grid.vtk").mesh
    np.testing.assert_array_equal(mesh.face_sizes, [4, 3, 4])
    cloud = pv.PolyData(_cloud(40).vertices)
    cloud.save(tmp_path / "cloud.vtk")
    assert load_mesh(tmp_path / "cloud.vtk").mesh.is_points


def test_vtk_writers_are_readable_by_pyvista(ict_neutral, tmp_path):
    import pyvista as pv

    for name, options in (("a.vtk", {"binary": True}), ("b.vtk", {"binary": False}), ("c.vtp", {})):
        save_mesh(ict_neutral.mesh, tmp_path / name, **options)
        read = pv.read(tmp_path / name)
        assert read.n_points == 26719 and read.n_cells == 26384


# ---------------------------------------------------------------------------- dispatch

def test_content_wins_over_a_wrong_extension(tmp_path, make_file):
    mesh = Mesh.from_triangles([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    save_mesh(mesh, tmp_path / "real.ply")
    fake = make_file("really-a-ply.obj", (tmp_path / "real.ply").read_bytes())
    loaded = load_mesh(fake)
    assert loaded.format == "ply"
    assert any("despite" in w for w in loaded.warnings)
    unnamed = make_file("noextension", (tmp_path / "real.ply").read_bytes())
    assert load_mesh(unnamed).format == "ply"


def test_save_mesh_is_atomic_and_reports_unknown_formats(tmp_path):
    from faceapp.errors import MeshWriteError

    mesh = Mesh.from_triangles([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    with pytest.raises(MeshWriteError, match="format"):
        save_mesh(mesh, tmp_path / "x.fbx")
    with pytest.raises(MeshWriteError, match="does not exist"):
        save_mesh(mesh, tmp_path / "missing" / "x.obj")
    assert sorted(p.name for p in tmp_path.iterdir()) == []
