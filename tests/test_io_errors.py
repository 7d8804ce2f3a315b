"""Bad input gets a specific MeshLoadError subclass with a one-line reason, from the loader and
through ``faceapp info`` (exit 1, ``faceapp: error: ...`` on stderr; usage errors exit 2)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys

import numpy as np
import pytest

from faceapp.cli.main import main
from faceapp.core.mesh import Mesh
from faceapp.errors import (EmptyMeshError, FaceIndexError, MeshFileError, MeshFormatError,
                            MeshTooLargeError, NonFiniteCoordinatesError, TruncatedMeshError, UnknownFormatError)
from faceapp.io.meshes import load_mesh, save_mesh

TRIANGLE = Mesh.from_triangles([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
PLY_HEADER = ("ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
              "element face {nf}\nproperty list uchar int vertex_indices\nend_header\n")


def ply_bytes(binary=True) -> bytes:
    from faceapp.io.ply import format_ply

    return format_ply(TRIANGLE, binary=binary)


# each case: file name, content, expected error class, text the message must contain
CASES = {
    "unknown format": ("notes.xyz", "hello world\n", UnknownFormatError, "unknown mesh format"),
    "empty file": ("empty.obj", b"", EmptyMeshError, "empty"),
    "no vertices": ("comments.obj", "# only a comment\ng group\n", EmptyMeshError, "no vertices"),
    "nan coordinates": ("nan.obj", "v 0 0 0\nv nan 0 0\nv 1 inf 0\nf 1 2 3\n", NonFiniteCoordinatesError,
                        "2 of 3 vertices"),
    "huge numbers": ("huge.off", "OFF\n3 1 0\n1e999 0 0\n0 1 0\n0 0 1\n3 0 1 2\n", NonFiniteCoordinatesError,
                     "1 of 3"),
    "obj face index": ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n", FaceIndexError, "line 5"),
    "obj index zero": ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", FaceIndexError, "index 0"),
    "off face index": ("index.off", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 9\n", FaceIndexError,
                       "face 1 (line 7) refers to vertex 9"),
    "ply face index": ("index.ply", PLY_HEADER.format(fmt="ascii", nv=3, nf=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n",
                       FaceIndexError, "refers to vertex 5"),
    "ply wrong vertex count": ("count.ply", PLY_HEADER.format(fmt="ascii", nv=5, nf=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
                               TruncatedMeshError, "declares"),
    "ply absurd count": ("absurd.ply", PLY_HEADER.format(fmt="binary_little_endian", nv=10**15, nf=1)
                         + "\0" * 40, TruncatedMeshError, "declares 1000000000000000 rows"),
    "ply truncated binary": ("cut.ply", ply_bytes()[:-3], TruncatedMeshError, "face"),
    "ply garbage": ("garbage.ply", b"ply\nformat binary_little_endian 1.0\n\x00\xff\xfe garbage", MeshFormatError,
                    "end_header"),
    "ply bad keyword": ("keyword.ply", "ply\nformat ascii 1.0\nelemnt vertex 3\nend_header\n", MeshFormatError,
                        "unknown keyword"),
    "ply not a number": ("word.ply", PLY_HEADER.format(fmt="ascii", nv=3, nf=0) + "0 0 0\n1 zero 0\n0 1 0\n",
                         MeshFormatError, "'zero' is not a number"),
    "stl truncated binary": ("cut.stl", b"\0" * 80 + struct.pack("<I", 3) + b"\0" * 60, TruncatedMeshError,
                             "declares 3 triangles"),
    "stl absurd count": ("absurd.stl", b"\0" * 80 + struct.pack("<I", 2**32 - 1) + b"\0" * 50, TruncatedMeshError,
                         "4294967295 triangles"),
    "stl ascii malformed": ("bad.stl", "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
                            "endloop\nendfacet\nendsolid x\n", MeshFormatError, "malformed STL facet"),
    "off truncated": ("cut.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n", TruncatedMeshError, "only 2 lines follow"),
    "off not off": ("word.off", "COOF\n3 1 0\n", MeshFormatError, "OFF keyword"),
    "glb truncated": ("cut.glb", b"glTF" + struct.pack("<II", 2, 5000) + b"\0" * 20, TruncatedMeshError,
                      "declares 5000 bytes"),
    "gltf not json": ("bad.gltf", '{"asset": {"version": "2.0"}, "meshes": [', MeshFormatError, "not valid"),
    "gltf missing buffer file": ("ext.gltf", '{"asset": {"version": "2.0"}, "buffers": [{"uri": "gone.bin", '
                                 '"byteLength": 12}]}', MeshFileError, "gone.bin"),
    "vtk truncated": ("cut.vtk", "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 4 float\n0 0 0 1 0 0\n",
                      TruncatedMeshError, "POINTS"),
    "vtk unsupported dataset": ("grid.vtk", "# vtk DataFile Version 3.0\nx\nASCII\nDATASET STRUCTURED_POINTS\n",
                                MeshFormatError, "not supported"),
    "vtp not xml": ("bad.vtp", '<?xml version="1.0"?>\n<VTKFile type="PolyData"><PolyData><Piece NumberOfPoints="3">'
                    '<Points><DataArray type="Float32" NumberOfComponents="3" format="ascii">0 0',
                    MeshFormatError, "VTK XML"),
    "binary in text obj": ("nul.obj", b"v 0 0 0\n\x00\x01\x02", MeshFormatError, "NUL byte"),
}


def write_case(tmp_path, name):
    filename, content, error, text = CASES[name]
    path = tmp_path / filename
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    return path, error, text


@pytest.mark.parametrize("name", sorted(CASES))
def test_loader_error(name, tmp_path):
    path, error, text = write_case(tmp_path, name)
    with pytest.raises(error) as info:
        load_mesh(path)
    message = str(info.value)
    assert text in message
    assert "\n" not in message and message.startswith(str(path))


@pytest.mark.parametrize("name", sorted(CASES))
def test_cli_error(name, tmp_path, capsys):
    path, error, text = write_case(tmp_path, name)
    assert main(["info", str(path)]) == 1
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("faceapp: error: ") and text in lines[0]
    assert captured.out == ""


def test_missing_file_and_folder(tmp_path, capsys):
    with pytest.raises(MeshFileError, match="no such file"):
        load_mesh(tmp_path / "nothing.obj")
    with pytest.raises(MeshFileError, match="folder"):
        load_mesh(tmp_path)
    assert main(["info", str(tmp_path / "nothing.obj")]) == 1
    assert "no such file" in capsys.readouterr().err


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their permissions")
def test_unreadable_file(tmp_path):
    path = tmp_path / "secret.obj"
    path.write_text("v 0 0 0\n")
    path.chmod(0)
    with pytest.raises(MeshFileError, match="permission"):
        load_mesh(path)


def test_degenerate_faces_dropped_with_a_count(tmp_path):
    text = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 5 5 5\n"
            "f 1 2 3\nf 1 1 2\nf 1 2 4\nf 1 2 3 3\n")  # good, repeated, collinear, collapsed quad
    path = tmp_path / "degenerate.obj"
    path.write_text(text)
    loaded = load_mesh(path)
    assert loaded.mesh.n_faces == 2
    assert loaded.mesh.n_vertices == 5  # the order is sacred: nothing removed
    warnings = " | ".join(loaded.warnings)
    assert "dropped 1 degenerate face(s) with fewer than 3 distinct vertices" in warnings
    assert "dropped 1 degenerate face(s) of zero area" in warnings
    assert "kept 1 face(s) that repeat a vertex" in warnings
    assert "2 vertex(es) are used by no face" in warnings  # (2 0 0) only served the dropped face


def test_every_face_degenerate_is_empty(tmp_path):
    path = tmp_path / "flat.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(EmptyMeshError, match="every face is degenerate"):
        load_mesh(path)


def _sparse_file(path, header: bytes, size: int):
    with open(path, "wb") as stream:
        stream.write(header)
        stream.truncate(size)  # a hole: takes no disk space


def test_mesh_too_large_for_memory_is_refused_before_reading(tmp_path):
    from faceapp.io.memory import available_memory

    count = int(available_memory() // 12) + 1
    header = PLY_HEADER.format(fmt="binary_little_endian", nv=count, nf=0).encode()
    path = tmp_path / "huge.ply"
    _sparse_file(path, header, len(header) + 12 * count)
    with pytest.raises(MeshTooLargeError, match="memory"):
        load_mesh(path)
    stl = tmp_path / "huge.stl"
    triangles = int(available_memory() // 50) + 1
    _sparse_file(stl, b"\0" * 80 + struct.pack("<I", min(triangles, 2**32 - 1)), 84 + 50 * min(triangles, 2**32 - 1))
    with pytest.raises(MeshTooLargeError):
        load_mesh(stl)


def test_memory_estimate_from_the_header(tmp_path, monkeypatch):
    """A header's counts are checked against the memory left before arrays are allocated."""
    import faceapp.io.memory as memory

    path = tmp_path / "big.ply"
    save_mesh(Mesh.points(np.random.default_rng(0).normal(size=(20000, 3))), path)
    monkeypatch.setattr(memory, "available_memory", lambda: 400_000)  # a machine with 400 kB free
    with pytest.raises(MeshTooLargeError, match="would need about"):
        load_mesh(path)


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as info:
        main(["info", "--no-such-option"])
    assert info.value.code == 2
    assert main(["info"]) == 2


def test_cli_in_a_subprocess(tmp_path):
    path, _, text = write_case(tmp_path, "ply face index")
    result = subprocess.run([sys.executable, "-m", "faceapp", "info", str(path)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("faceapp: error: ") and text in result.stderr
    assert "Traceback" not in result.stderr
