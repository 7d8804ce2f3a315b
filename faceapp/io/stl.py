"""STL reading and writing (binary and ASCII).

STL stores every triangle's three corners separately; the reader merges corners with
exactly the same coordinates into shared vertices (in order of first appearance) and says
so in a warning, so the result has the connectivity of the original mesh.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from faceapp.core.geometry import coincident_points
from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, MeshFormatError, TruncatedMeshError
from faceapp.io.memory import check_memory
from faceapp.io.validation import build_mesh, check_finite, decode_text, parse_numbers

_BINARY_RECORD = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
_FACET = re.compile(
    r"facet\s+normal\s+(\S+)\s+(\S+)\s+(\S+)\s+outer\s+loop\s+"
    r"vertex\s+(\S+)\s+(\S+)\s+(\S+)\s+vertex\s+(\S+)\s+(\S+)\s+(\S+)\s+vertex\s+(\S+)\s+(\S+)\s+(\S+)\s+"
    r"endloop\s+endfacet", re.IGNORECASE)


def is_binary_stl(data: bytes) -> bool:
    """True when the size matches a binary STL's triangle count (even if it starts with 'solid')."""
    if len(data) < 84:
        return False
    count = int.from_bytes(data[80:84], "little")
    if 84 + 50 * count == len(data):
        return True
    return not data[:1024].lstrip().lower().startswith(b"solid")


def merge_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shared vertices of (t, 3, 3) triangle corners: ((n, 3) vertices in first-appearance order, (t, 3) indices)."""
    flat = corners.reshape(-1, 3) + 0.0  # -0.0 and 0.0 are the same point
    first, inverse = coincident_points(flat)
    return flat[first], inverse.reshape(-1, 3)


def _binary_corners(data: bytes, path) -> tuple[np.ndarray, list[str]]:
    warnings = []
    if len(data) < 84:
        raise TruncatedMeshError(path, f"binary STL needs an 84-byte header, the file has {len(data)} bytes")
    count = int.from_bytes(data[80:84], "little")
    need = 84 + 50 * count
    if need > len(data):
        raise TruncatedMeshError(path, f"binary STL header declares {count} triangles ({need} bytes), "
                                       f"the file has {len(data)} bytes")
    if need < len(data):
        warnings.append(f"ignored {len(data) - need} byte(s) after the {count} STL triangles")
    check_memory(path, count * 9 * 8 * 4, "the STL triangles")
    records = np.frombuffer(data, _BINARY_RECORD, count, 84)
    return records["corners"].astype(np.float64), warnings


def _ascii_corners(data: bytes, path) -> tuple[np.ndarray, list[str]]:
    text, warnings = decode_text(path, data, "ASCII STL")
    facets = _FACET.findall(text)
    announced = len(re.findall(r"\bfacet\b", text, re.IGNORECASE))
    if announced != len(facets):
        # report the first facet that does not match the strict pattern
        position = 0
        for match in _FACET.finditer(text):
            if text[position:match.start()].lower().count("facet"):
                break
            position = match.end()
        line = text.count("\n", 0, text.lower().find("facet", position)) + 1
        raise MeshFormatError(path, f"line {line}: malformed STL facet (expected 'facet normal', "
                                    f"'outer loop', 3 'vertex' lines, 'endloop', 'endfacet')")
    if not facets:
        raise EmptyMeshError(path, "ASCII STL file has no facets")
    values = parse_numbers(path, " ".join(" ".join(f) for f in facets), "STL facets")
    return values.reshape(-1, 12)[:, 3:].reshape(-1, 3, 3), warnings


def read_stl(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read STL content into a triangle Mesh with coincident corners merged."""
    corners, warnings = (_binary_corners if is_binary_stl(data) else _ascii_corners)(data, path)
    if len(corners) == 0:
        raise EmptyMeshError(path, "STL file has no triangles")
    check_finite(path, corners.reshape(-1, 3), "triangle corners")
    vertices, triangles = merge_corners(corners)
    warnings.append(f"merged {3 * len(corners)} STL triangle corners into {len(vertices)} shared vertices")
    return build_mesh(path, vertices, triangles.ravel(), np.arange(len(triangles) + 1) * 3), warnings


def format_stl(mesh: Mesh, binary: bool = True, name: str = "faceapp") -> bytes:
    """STL bytes of the mesh's fan triangulation (binary float32 unless ``binary=False``)."""
    from faceapp.core.geometry import triangle_normals

    triangles = mesh.triangles
    corners = mesh.vertices[triangles]
    normals = triangle_normals(mesh.vertices, triangles) if len(triangles) else np.zeros((0, 3))
    if binary:
        records = np.zeros(len(triangles), _BINARY_RECORD)
        records["normal"] = normals
        records["corners"] = corners
        header = f"binary STL written by {name}".encode("ascii")[:80].ljust(80, b" ")
        return header + np.uint32(len(triangles)).tobytes() + records.tobytes()
    lines = [f"solid {name}"]
    for normal, tri in zip(normals.tolist(), corners.tolist()):
        lines.append("  facet normal " + " ".join(map(repr, normal)))
        lines.append("    outer loop")
        lines.extend("      vertex " + " ".join(map(repr, corner)) for corner in tri)
        lines.append("    endloop")
        lines.append("  endfacet")
    lines.append(f"endsolid {name}")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_stl(mesh: Mesh, path, fmt: str = "stl", binary: bool = True) -> list[str]:
    """Write the mesh's triangles as STL; returns what STL cannot hold."""
    from faceapp.errors import MeshWriteError

    if mesh.is_points:
        raise MeshWriteError(f"{path}: STL cannot hold a point cloud")
    warnings = []
    if mesh.kind != "triangles":
        warnings.append("polygons written as fan triangles (STL holds triangles only)")
    if mesh.uvs is not None or mesh.colors is not None:
        warnings.append("UVs and colours are not written (STL holds geometry only)")
    if binary:
        warnings.append("coordinates rounded to 32-bit floats (binary STL)")
    Path(path).write_bytes(format_stl(mesh, binary=binary))
    return warnings
