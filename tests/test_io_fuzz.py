"""Fuzzing every mesh reader with hypothesis: at least 1,000 malformed files each.

Each example starts from a small valid file of the format (written by faceapp's own
writers, or VTK's for .vtp) and applies a few mutations: truncation, byte flips, inserted or
deleted bytes, garbage, a number replaced by a huge / negative / NaN / absurd count, a
duplicated slice, a change of text encoding. Every outcome must be a valid Mesh or a
MeshLoadError subclass: no other exception, and no example may take longer than a hard limit
(a SIGALRM guard turns a hang into a failure).
"""

from __future__ import annotations

import re
import signal
import tempfile
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from faceapp.core.mesh import Mesh
from faceapp.errors import MeshLoadError
from faceapp.io.meshes import load_mesh, save_mesh

EXAMPLES = 1000
HARD_LIMIT_SECONDS = 20
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
REPLACEMENTS = [b"nan", b"-nan", b"inf", b"-inf", b"1e999", b"-1", b"-2147483648", b"0", b"-0", b"3.5",
                b"4294967295", b"18446744073709551616", b"99999999999999999999", b"1e308", b"2147483647",
                b"0x10", b"1_000", b"", b"abc", b"1e-400"]


def base_mesh() -> Mesh:
    """A cube of quads with UVs per corner, colours and two groups."""
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
                        dtype=np.float64) * [2.0, 3.0, 1.5]
    quads = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]])
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    return Mesh.from_polygons(vertices, quads, uvs=uvs, face_uvs=np.tile(np.arange(4), 6),
                              colors=np.linspace(0, 1, 24).reshape(8, 3),
                              face_groups=[0, 0, 0, 1, 1, 1], group_names=("a", "b"))


def triangle_mesh() -> Mesh:
    mesh = base_mesh()
    return Mesh.from_triangles(mesh.vertices, mesh.triangles, colors=mesh.colors)


# reader name -> (file suffix, save_mesh options, mesh)
READERS = {
    "obj": (".obj", {}, base_mesh),
    "ply-ascii": (".ply", {"binary": False}, base_mesh),
    "ply-binary": (".ply", {"binary": True}, base_mesh),
    "stl-ascii": (".stl", {"binary": False}, triangle_mesh),
    "stl-binary": (".stl", {"binary": True}, triangle_mesh),
    "off": (".off", {}, base_mesh),
    "gltf": (".gltf", {}, triangle_mesh),
    "glb": (".glb", {}, triangle_mesh),
    "vtk-ascii": (".vtk", {"binary": False}, base_mesh),
    "vtk-binary": (".vtk", {"binary": True}, base_mesh),
    "vtp": (".vtp", {"binary": True}, base_mesh),
}

_BASES: dict[str, bytes] = {}


def base_bytes(reader: str) -> bytes:
    if reader not in _BASES:
        suffix, options, make = READERS[reader]
        with tempfile.TemporaryDirectory() as folder:
            path = Path(folder) / f"base{suffix}"
            save_mesh(make(), path, **options)
            _BASES[reader] = path.read_bytes()
    return _BASES[reader]


@st.composite
def mutated(draw, base: bytes) -> bytes:
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "number", "number", "garbage",
                                   "duplicate", "encoding", "count"]))
        size = len(data)
        if op == "truncate":
            data = data[:draw(st.integers(0, size))]
        elif op == "flip" and size:
            data[draw(st.integers(0, size - 1))] = draw(st.integers(0, 255))
        elif op == "insert":
            at = draw(st.integers(0, size))
            data[at:at] = draw(st.binary(min_size=1, max_size=24))
        elif op == "delete" and size:
            start = draw(st.integers(0, size - 1))
            del data[start:start + draw(st.integers(1, 32))]
        elif op == "number":
            matches = list(NUMBER.finditer(data))
            if matches:
                match = matches[draw(st.integers(0, len(matches) - 1))]
                data[match.start():match.end()] = draw(st.sampled_from(REPLACEMENTS))
        elif op == "garbage":
            data = bytearray(draw(st.binary(max_size=300)))
        elif op == "duplicate" and size:
            start = draw(st.integers(0, size - 1))
            piece = data[start:start + draw(st.integers(1, 64))]
            at = draw(st.integers(0, size))
            data[at:at] = piece * draw(st.integers(1, 3))
        elif op == "encoding":
            text = bytes(data).decode("latin-1")
            data = bytearray(text.encode(draw(st.sampled_from(["utf-16", "utf-16-be", "utf-32", "utf-8"]))))
        elif op == "count" and size >= 4:  # an absurd 32-bit count anywhere (binary headers, chunk lengths)
            at = draw(st.integers(0, size - 4))
            data[at:at + 4] = draw(st.sampled_from([2**32 - 1, 2**31, 10**9, 123456789])).to_bytes(4, "little")
    return bytes(data)


class Hang(Exception):
    pass


@contextmanager
def hard_limit(seconds: int):
    def alarm(signum, frame):
        raise Hang(f"a reader ran for more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def check_outcome(path: Path) -> None:
    with hard_limit(HARD_LIMIT_SECONDS):
        try:
            loaded = load_mesh(path)
        except MeshLoadError as error:
            assert "\n" not in str(error)
            return
    mesh = loaded.mesh
    assert isinstance(mesh, Mesh) and mesh.n_vertices > 0
    assert np.isfinite(mesh.vertices).all()
    assert mesh.face_vertices.size == 0 or mesh.face_vertices.max() < mesh.n_vertices


@pytest.mark.slow
@pytest.mark.parametrize("reader", sorted(READERS))
def test_reader_survives_malformed_files(reader):
    suffix = READERS[reader][0]
    base = base_bytes(reader)
    check_outcome_of_base = tempfile.TemporaryDirectory()
    folder = Path(check_outcome_of_base.name)
    path = folder / f"fuzz{suffix}"
    path.write_bytes(base)
    assert load_mesh(path).mesh.n_vertices == 8  # the starting point is valid

    @settings(max_examples=EXAMPLES, deadline=timedelta(seconds=5), database=None, derandomize=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(mutated(base))
    def fuzz(data):
        path.write_bytes(data)
        check_outcome(path)

    try:
        fuzz()
    finally:
        check_outcome_of_base.cleanup()
