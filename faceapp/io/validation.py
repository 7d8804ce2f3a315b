"""Checks every mesh reader shares: face indices in range, finite coordinates, degenerate faces.

Readers call :func:`check_face_indices` and :func:`check_finite` before building a
:class:`~faceapp.core.mesh.Mesh`; :func:`clean_mesh` then drops degenerate faces and counts
unused vertices (which are kept: the vertex order is what expressions and landmarks refer to).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, FaceIndexError, MeshFormatError, NonFiniteCoordinatesError

#: A polygon whose fan triangles sum to less than this fraction of the squared bounding-box
#: diagonal has zero area (collinear or coincident corners up to rounding).
ZERO_AREA_FRACTION = 1e-14
#: Coordinates beyond this magnitude are refused: no unit system puts a face there, and
#: squared distances of such values overflow.
MAX_COORDINATE = 1e18


def offsets_from_sizes(sizes) -> np.ndarray:
    """(f + 1,) int64 CSR offsets from (f,) polygon sizes."""
    sizes = np.asarray(sizes, dtype=np.int64)
    offsets = np.zeros(len(sizes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    return offsets


def check_face_indices(path, face_vertices, face_offsets, n_vertices: int,
                       describe: Callable[[int], str] | None = None) -> None:
    """Raise FaceIndexError naming the first face whose corner is not in [0, n_vertices).

    face_vertices : (k,) int   flat corners
    face_offsets  : (f + 1,) int
    describe      : face index -> text such as "face 12 (line 40)"; default "face <i>"
    """
    fv = np.asarray(face_vertices)
    if fv.size == 0:
        return
    bad = (fv < 0) | (fv >= n_vertices)
    if not bad.any():
        return
    corner = int(np.argmax(bad))
    face = int(np.searchsorted(np.asarray(face_offsets), corner, side="right") - 1)
    name = describe(face) if describe else f"face {face + 1}"
    count = int(np.count_nonzero(
        np.add.reduceat(bad.astype(np.int64), np.asarray(face_offsets)[:-1]) > 0)) if len(face_offsets) > 1 else 1
    others = f" ({count - 1} more such face(s))" if count > 1 else ""
    raise FaceIndexError(path, f"{name} refers to vertex {int(fv[corner])}, but there are only "
                               f"{n_vertices} vertices (indices 0..{n_vertices - 1}){others}")


#: one of each kind of row :func:`check_finite` reports
_SINGULAR = {"vertices": "vertex", "triangle corners": "triangle corner", "normals": "normal", "points": "point"}


def check_finite(path, vertices: np.ndarray, what: str = "vertices") -> None:
    """Raise NonFiniteCoordinatesError saying how many rows of ``vertices`` are NaN, infinite or
    beyond MAX_COORDINATE (where squared distances overflow)."""
    with np.errstate(invalid="ignore"):
        finite = (np.abs(vertices) <= MAX_COORDINATE).all(axis=1)
    if finite.all():
        return
    bad = np.flatnonzero(~finite)
    huge = np.isfinite(vertices[bad]).all()
    kind = f"absurdly large (beyond {MAX_COORDINATE:g})" if huge else "NaN or infinite"
    raise NonFiniteCoordinatesError(
        path, f"{len(bad)} of {len(vertices)} {what} have {kind} coordinates "
              f"(first: {_SINGULAR.get(what, what)} {int(bad[0])}, counting from 0)")


def build_mesh(path, vertices, face_vertices=None, face_offsets=None,
               describe: Callable[[int], str] | None = None, **attributes) -> Mesh:
    """A Mesh after the index and finiteness checks, with reader errors as MeshLoadError."""
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(vertices) == 0:
        raise EmptyMeshError(path, "no vertices")
    check_finite(path, vertices)
    if face_vertices is None:
        face_vertices = np.zeros(0, np.int64)
        face_offsets = np.zeros(1, np.int64)
    face_vertices = np.asarray(face_vertices, dtype=np.int64).ravel()
    face_offsets = np.asarray(face_offsets, dtype=np.int64).ravel()
    check_face_indices(path, face_vertices, face_offsets, len(vertices), describe)
    try:
        return Mesh(vertices=vertices, face_vertices=face_vertices, face_offsets=face_offsets, **attributes)
    except ValueError as error:  # inconsistent attribute arrays: the file's fault
        raise MeshFormatError(path, str(error)) from None


def keep_faces(mesh: Mesh, keep) -> Mesh:
    """The mesh with only the polygons where ``keep`` (f,) bool is true; vertices untouched."""
    keep = np.asarray(keep, dtype=bool)
    if keep.all():
        return mesh
    sizes = mesh.face_sizes[keep]
    corner_keep = np.repeat(keep, mesh.face_sizes)
    changes = dict(face_vertices=mesh.face_vertices[corner_keep], face_offsets=offsets_from_sizes(sizes))
    for name in ("face_uvs", "face_normals"):
        value = getattr(mesh, name)
        if value is not None:
            changes[name] = value[corner_keep]
    for name in ("face_groups", "face_materials"):
        value = getattr(mesh, name)
        if value is not None:
            changes[name] = value[keep]
    return replace(mesh, **changes)


def polygon_distinct_counts(mesh: Mesh) -> np.ndarray:
    """(f,) int: how many distinct vertices each polygon has."""
    if mesh.is_points:
        return np.zeros(0, np.int64)
    sizes = mesh.face_sizes
    if np.all(sizes == sizes[0]):  # all triangles or all quads: one sort per row
        rows = np.sort(mesh.face_vertices.reshape(-1, int(sizes[0])), axis=1)
        return 1 + np.count_nonzero(rows[:, 1:] != rows[:, :-1], axis=1)
    face_of_corner = np.repeat(np.arange(mesh.n_faces), mesh.face_sizes)
    order = np.lexsort((mesh.face_vertices, face_of_corner))
    fv, ff = mesh.face_vertices[order], face_of_corner[order]
    new = np.ones(len(fv), dtype=bool)
    new[1:] = (fv[1:] != fv[:-1]) | (ff[1:] != ff[:-1])
    return np.bincount(ff[new], minlength=mesh.n_faces)


def polygon_areas(mesh: Mesh) -> np.ndarray:
    """(f,) float: sum of the fan-triangle areas of every polygon."""
    tri = mesh.triangles
    v = mesh.vertices
    areas = 0.5 * np.linalg.norm(np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]), axis=1)
    return np.bincount(mesh.triangle_face, weights=areas, minlength=mesh.n_faces)


def clean_mesh(mesh: Mesh, path="") -> tuple[Mesh, list[str]]:
    """Drop degenerate polygons (fewer than 3 distinct corners, or zero area); count unused vertices.

    Polygons that repeat a corner but still span an area are kept (a collapsed quad is a
    triangle); they are counted in a warning. Returns the cleaned mesh and warnings.
    """
    warnings: list[str] = []
    if mesh.is_points:
        return mesh, warnings
    distinct = polygon_distinct_counts(mesh)
    few = distinct < 3
    tiny = (polygon_areas(mesh) <= ZERO_AREA_FRACTION * max(mesh.diagonal, 1e-300) ** 2) & ~few
    if few.any():
        warnings.append(f"dropped {int(few.sum())} degenerate face(s) with fewer than 3 distinct vertices")
    if tiny.any():
        warnings.append(f"dropped {int(tiny.sum())} degenerate face(s) of zero area")
    repeated = (distinct < mesh.face_sizes) & ~few & ~tiny
    if repeated.any():
        warnings.append(f"kept {int(repeated.sum())} face(s) that repeat a vertex")
    mesh = keep_faces(mesh, ~(few | tiny))
    if mesh.is_points:
        raise EmptyMeshError(path, "every face is degenerate")
    used = np.zeros(mesh.n_vertices, dtype=bool)
    used[mesh.face_vertices] = True
    unused = int(mesh.n_vertices - used.sum())
    if unused:
        warnings.append(f"{unused} vertex(es) are used by no face (kept, the vertex order is preserved)")
    return mesh, warnings


def decode_text(path, data: bytes, what: str = "text") -> tuple[str, list[str]]:
    """Decode a text mesh file: UTF-8 (BOM allowed), UTF-16 with a BOM, else Latin-1 with a warning.

    Raises MeshFormatError for binary content (NUL bytes in a file without a UTF-16 BOM).
    """
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    elif data.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return data.decode("utf-16"), ["the file is UTF-16 text"]
        except UnicodeDecodeError as error:
            raise MeshFormatError(path, f"broken UTF-16 {what} at byte {error.start}") from None
    nul = data.find(b"\x00")
    if nul >= 0:
        raise MeshFormatError(path, f"binary data (a NUL byte at offset {nul}) in a {what} file")
    try:
        return data.decode("utf-8"), []
    except UnicodeDecodeError as error:
        return data.decode("latin-1"), [f"not valid UTF-8 (byte {error.start}); read as Latin-1"]


def parse_numbers(path, text, what: str = "data", line_offset: int = 0, line_numbers: bool = True) -> np.ndarray:
    """(m,) float64 of every whitespace-separated number in ``text`` (str or bytes).

    Raises MeshFormatError naming the first token that is not a number and its line.
    """
    if isinstance(text, bytes):
        text = text.decode("latin-1")
    try:
        return np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        pass
    for number, line in enumerate(text.splitlines(), start=1 + line_offset):
        where = f"line {number}: " if line_numbers else ""
        for token in line.split():
            try:
                float(token)
            except ValueError:
                raise MeshFormatError(path, f"{where}{token[:30]!r} is not a number in the {what}") from None
            if "_" in token or token.lower().startswith(("0x", "-0x", "+0x")):
                raise MeshFormatError(path, f"{where}{token[:30]!r} is not a number in the {what}")
    raise MeshFormatError(path, f"unreadable numbers in the {what}")


def as_indices(path, values: np.ndarray, what: str) -> np.ndarray:
    """int64 of float values that must be whole numbers (face indices, counts)."""
    values = np.asarray(values)
    if values.dtype.kind == "f":
        bad = ~np.isfinite(values) | (values != np.round(values)) | (np.abs(values) > 2**62)
        if bad.any():
            first = int(np.argmax(bad))
            raise MeshFormatError(path, f"{what} holds {values[first]!r}, not a whole number")
    return values.astype(np.int64)
