"""VTK files: legacy ``.vtk`` (read and written here) and XML PolyData ``.vtp`` (through VTK).

Legacy files (versions 2.0-5.1, ASCII or big-endian binary) are parsed here so that every
count is checked against the bytes that follow before anything is allocated; POLYDATA
(``VERTICES``, ``POLYGONS``, ``TRIANGLE_STRIPS``; ``LINES`` skipped) and UNSTRUCTURED_GRID
(vertex, triangle, strip, polygon, pixel and quad cells; other cells skipped) are read with
point colours (``COLOR_SCALARS`` or 3/4-component unsigned-char ``SCALARS``), ``NORMALS`` and
2D ``TEXTURE_COORDINATES``. A file with only vertex cells or only points is a point cloud.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, MeshFormatError, MeshWriteError, TruncatedMeshError
from faceapp.io.memory import check_memory
from faceapp.io.validation import as_indices, build_mesh, offsets_from_sizes, parse_numbers

_TYPES = {"bit": None, "unsigned_char": "u1", "char": "i1", "unsigned_short": ">u2", "short": ">i2",
          "unsigned_int": ">u4", "int": ">i4", "unsigned_long": ">u8", "long": ">i8", "float": ">f4",
          "double": ">f8", "vtktypeint64": ">i8", "vtktypeuint64": ">u8", "vtkidtype": ">i4",
          "vtktypeint32": ">i4", "vtktypeuint32": ">u4", "vtktypeint8": "i1", "vtktypeuint8": "u1"}
_CELL_SECTIONS = ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS", "CELLS")
_ATTRIBUTE_SECTIONS = ("SCALARS", "COLOR_SCALARS", "LOOKUP_TABLE", "VECTORS", "NORMALS",
                       "TEXTURE_COORDINATES", "TENSORS", "FIELD", "GLOBAL_IDS", "PEDIGREE_IDS", "METADATA")
# unstructured-grid cell types
_VTK_VERTEX, _VTK_POLY_VERTEX, _VTK_TRIANGLE, _VTK_STRIP, _VTK_POLYGON, _VTK_PIXEL, _VTK_QUAD = 1, 2, 5, 6, 7, 8, 9


class _Cursor:
    """Walks a legacy VTK file: keyword lines, then ASCII numbers or big-endian binary blocks."""

    def __init__(self, data: bytes, path, binary: bool, pos: int):
        self.data, self.path, self.binary, self.pos = data, path, binary, pos

    def line(self) -> list[str] | None:
        """Tokens of the next non-empty line, or None at the end."""
        data = self.data
        while self.pos < len(data):
            end = data.find(b"\n", self.pos)
            end = len(data) if end < 0 else end
            raw = data[self.pos:end]
            self.pos = end + 1
            tokens = raw.decode("latin-1").split()
            if tokens:
                return tokens
        return None

    def peek(self) -> list[str] | None:
        saved = self.pos
        tokens = self.line()
        self.pos = saved
        return tokens

    def values(self, count: int, type_name: str, what: str) -> np.ndarray:
        """``count`` numbers of VTK type ``type_name`` (float64 for ASCII, typed for binary)."""
        if count < 0:
            raise MeshFormatError(self.path, f"negative count in {what}")
        code = _TYPES.get(type_name.lower())
        if code is None:
            raise MeshFormatError(self.path, f"unsupported VTK data type {type_name[:20]!r} in {what}")
        remaining = len(self.data) - self.pos
        if self.binary:
            size = np.dtype(code).itemsize * count
            if size > remaining:
                raise TruncatedMeshError(self.path, f"{what} declares {count} values ({size} bytes), "
                                                    f"only {remaining} bytes remain")
            values = np.frombuffer(self.data, code, count, self.pos)
            self.pos += size
            return values
        if 2 * count > remaining + 1:
            raise TruncatedMeshError(self.path, f"{what} declares {count} values, the rest of the file "
                                                f"({remaining} bytes) cannot hold them")
        check_memory(self.path, count * 60, what)
        parts = self.data[self.pos:].split(None, count)
        if len(parts) < count:
            raise TruncatedMeshError(self.path, f"{what} declares {count} values, only {len(parts)} follow")
        rest = parts[count] if len(parts) > count else b""
        self.pos = len(self.data) - len(rest)
        return parse_numbers(self.path, b" ".join(parts[:count]), what, line_numbers=False)

    def skip_metadata(self) -> None:
        """Skip a METADATA block: everything up to the next empty line."""
        match = re.compile(rb"\n[ \t\r]*\n").search(self.data, self.pos)
        self.pos = match.end() if match else len(self.data)


def _count(path, token: str, what: str) -> int:
    if not token.isdigit():
        raise MeshFormatError(path, f"bad count {token[:20]!r} in {what}")
    return int(token)


def _read_cells(cursor: _Cursor, tokens: list[str], path) -> tuple[np.ndarray, np.ndarray]:
    """(flat connectivity, (cells + 1,) offsets) of a VERTICES/POLYGONS/CELLS section."""
    keyword = tokens[0]
    if len(tokens) < 3:
        raise MeshFormatError(path, f"{keyword} needs two counts")
    first, second = _count(path, tokens[1], keyword), _count(path, tokens[2], keyword)
    following = cursor.peek()
    if following and following[0] == "OFFSETS":  # file version 5.x: offsets + connectivity arrays
        cursor.line()
        offsets = as_indices(path, cursor.values(first, following[1] if len(following) > 1 else "vtktypeint64",
                                                 f"{keyword} offsets"), f"{keyword} offsets")
        header = cursor.line()
        if not header or header[0] != "CONNECTIVITY":
            raise MeshFormatError(path, f"{keyword} OFFSETS must be followed by CONNECTIVITY")
        connectivity = as_indices(path, cursor.values(second, header[1] if len(header) > 1 else "vtktypeint64",
                                                      f"{keyword} connectivity"), f"{keyword} connectivity")
        if len(offsets) == 0:
            offsets = np.zeros(1, np.int64)
        if offsets[0] != 0 or offsets[-1] != len(connectivity) or np.any(np.diff(offsets) < 0):
            raise MeshFormatError(path, f"{keyword} offsets do not match the connectivity")
        return connectivity, offsets
    # versions up to 4.2: "n size" then size ints, each cell as [count, ids...]
    flat = as_indices(path, cursor.values(second, "int", keyword), keyword)
    counts, starts = [], []
    position = 0
    values = flat.tolist()
    for _ in range(first):
        if position >= len(values):
            raise TruncatedMeshError(path, f"{keyword} declares {first} cells, the data ends before")
        c = values[position]
        if c < 0 or position + 1 + c > len(values):
            raise MeshFormatError(path, f"{keyword} cell at value {position} has a bad size {c}")
        counts.append(c)
        starts.append(position + 1)
        position += 1 + c
    counts = np.array(counts, dtype=np.int64)
    starts = np.array(starts, dtype=np.int64)
    within = np.arange(int(counts.sum())) - np.repeat(offsets_from_sizes(counts)[:-1], counts)
    return flat[np.repeat(starts, counts) + within], offsets_from_sizes(counts)


def _strip_triangles(connectivity: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(t, 3) triangles of triangle strips (alternating winding)."""
    triangles = []
    for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist()):
        strip = connectivity[a:b]
        for k in range(len(strip) - 2):
            tri = strip[[k, k + 1, k + 2]] if k % 2 == 0 else strip[[k + 1, k, k + 2]]
            triangles.append(tri)
    return np.array(triangles, dtype=np.int64).reshape(-1, 3)


def _read_attributes(cursor: _Cursor, n: int, path, store: dict, warnings: list[str]) -> None:
    """Read POINT_DATA / CELL_DATA attribute sections into ``store`` until the next data-set section."""
    while True:
        tokens = cursor.peek()
        if not tokens or tokens[0] not in _ATTRIBUTE_SECTIONS:
            return
        cursor.line()
        keyword = tokens[0]
        if keyword == "METADATA":
            cursor.skip_metadata()
        elif keyword == "SCALARS":
            if len(tokens) < 3:
                raise MeshFormatError(path, "SCALARS needs a name and a type")
            components = _count(path, tokens[3], "SCALARS") if len(tokens) > 3 else 1
            table = cursor.line()
            if not table or table[0] != "LOOKUP_TABLE":
                raise MeshFormatError(path, "SCALARS must be followed by LOOKUP_TABLE")
            values = cursor.values(n * components, tokens[2], f"SCALARS {tokens[1]}")
            store.setdefault("scalars", (tokens[1], tokens[2], values.reshape(n, components) if n else values))
        elif keyword == "COLOR_SCALARS":
            if len(tokens) < 3:
                raise MeshFormatError(path, "COLOR_SCALARS needs a name and a count")
            components = _count(path, tokens[2], "COLOR_SCALARS")
            values = cursor.values(n * components, "unsigned_char" if cursor.binary else "float", "COLOR_SCALARS")
            values = values.astype(np.float64) / (255.0 if cursor.binary else 1.0)
            if components in (3, 4):
                store.setdefault("colors", values.reshape(n, components))
        elif keyword == "LOOKUP_TABLE":
            size = _count(path, tokens[2], "LOOKUP_TABLE") if len(tokens) > 2 else 0
            cursor.values(size * 4, "unsigned_char" if cursor.binary else "float", "LOOKUP_TABLE")
        elif keyword in ("VECTORS", "NORMALS"):
            if len(tokens) < 3:
                raise MeshFormatError(path, f"{keyword} needs a name and a type")
            values = cursor.values(n * 3, tokens[2], keyword).reshape(n, 3)
            if keyword == "NORMALS":
                store.setdefault("normals", values)
        elif keyword == "TENSORS":
            if len(tokens) < 3:
                raise MeshFormatError(path, "TENSORS needs a name and a type")
            cursor.values(n * 9, tokens[2], keyword)
        elif keyword == "TEXTURE_COORDINATES":
            if len(tokens) < 4:
                raise MeshFormatError(path, "TEXTURE_COORDINATES needs a name, a dimension and a type")
            dim = _count(path, tokens[2], keyword)
            values = cursor.values(n * dim, tokens[3], keyword)
            if dim == 2:
                store.setdefault("uvs", values.reshape(n, 2))
        elif keyword in ("GLOBAL_IDS", "PEDIGREE_IDS"):
            cursor.values(n, tokens[2] if len(tokens) > 2 else "int", keyword)
        elif keyword == "FIELD":
            _skip_field(cursor, tokens, path)


def _skip_field(cursor: _Cursor, tokens: list[str], path) -> None:
    arrays = _count(path, tokens[2], "FIELD") if len(tokens) > 2 else 0
    for _ in range(arrays):
        header = cursor.line()
        if header and header[0] == "METADATA":
            cursor.skip_metadata()
            header = cursor.line()
        if not header or len(header) < 4:
            raise MeshFormatError(path, "FIELD array needs 'name components tuples type'")
        components, tuples = _count(path, header[1], "FIELD"), _count(path, header[2], "FIELD")
        cursor.values(components * tuples, header[3], f"FIELD array {header[0]}")
    following = cursor.peek()
    if following and following[0] == "METADATA":
        cursor.line()
        cursor.skip_metadata()


def read_vtk(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read a legacy VTK file (POLYDATA or UNSTRUCTURED_GRID) into a Mesh."""
    warnings: list[str] = []
    lines = data.split(b"\n", 3)
    if len(lines) < 4 or not lines[0].startswith(b"# vtk DataFile"):
        raise MeshFormatError(path, "not a legacy VTK file (no '# vtk DataFile' line)")
    mode = lines[2].strip().upper()
    if mode not in (b"ASCII", b"BINARY"):
        raise MeshFormatError(path, f"line 3 must say ASCII or BINARY, not {lines[2][:20]!r}")
    cursor = _Cursor(data, path, mode == b"BINARY", len(lines[0]) + len(lines[1]) + len(lines[2]) + 3)
    dataset = cursor.line()
    if not dataset or dataset[0] != "DATASET" or len(dataset) < 2:
        raise MeshFormatError(path, "expected a DATASET line after the header")
    kind = dataset[1].upper()
    if kind not in ("POLYDATA", "UNSTRUCTURED_GRID"):
        raise MeshFormatError(path, f"VTK DATASET {dataset[1][:30]} is not supported (only POLYDATA and UNSTRUCTURED_GRID)")
    points = None
    polygons, triangles_from_strips, point_store = [], [], {}
    cells = None
    skipped = {}
    while True:
        tokens = cursor.line()
        if tokens is None:
            break
        keyword = tokens[0]
        if keyword == "POINTS":
            if len(tokens) < 3:
                raise MeshFormatError(path, "POINTS needs a count and a type")
            n = _count(path, tokens[1], "POINTS")
            check_memory(path, n * 3 * 8 * 3, "the VTK points")
            points = cursor.values(3 * n, tokens[2], "POINTS").astype(np.float64).reshape(n, 3)
        elif keyword in _CELL_SECTIONS:
            connectivity, offsets = _read_cells(cursor, tokens, path)
            if keyword == "POLYGONS":
                polygons.append((connectivity, offsets))
            elif keyword == "TRIANGLE_STRIPS":
                triangles_from_strips.append(_strip_triangles(connectivity, offsets))
            elif keyword == "CELLS":
                cells = (connectivity, offsets)
            elif keyword == "LINES" and len(offsets) > 1:
                skipped["line"] = skipped.get("line", 0) + len(offsets) - 1
        elif keyword == "CELL_TYPES":
            n = _count(path, tokens[1], "CELL_TYPES") if len(tokens) > 1 else 0
            types = as_indices(path, cursor.values(n, "int", "CELL_TYPES"), "CELL_TYPES")
            if cells is None or len(types) != len(cells[1]) - 1:
                raise MeshFormatError(path, "CELL_TYPES does not match the CELLS section")
            polygons_ug, strips = _grid_cells(cells, types, skipped)
            polygons.append(polygons_ug)
            triangles_from_strips.append(strips)
        elif keyword == "POINT_DATA":
            n = _count(path, tokens[1], "POINT_DATA") if len(tokens) > 1 else 0
            if points is None or n != len(points):
                raise MeshFormatError(path, f"POINT_DATA {n} does not match the {0 if points is None else len(points)} points")
            _read_attributes(cursor, n, path, point_store, warnings)
        elif keyword == "CELL_DATA":
            n = _count(path, tokens[1], "CELL_DATA") if len(tokens) > 1 else 0
            _read_attributes(cursor, n, path, {}, warnings)
        elif keyword == "FIELD":
            _skip_field(cursor, tokens, path)
        elif keyword == "METADATA":
            cursor.skip_metadata()
        else:
            raise MeshFormatError(path, f"unknown VTK section {keyword[:30]!r}")
    if points is None or len(points) == 0:
        raise EmptyMeshError(path, "the VTK file has no points")
    for name, count in skipped.items():
        warnings.append(f"skipped {count} {name} cell(s)")
    flats = [p[0] for p in polygons if len(p[1]) > 1]
    sizes = [np.diff(p[1]) for p in polygons if len(p[1]) > 1]
    for strips in triangles_from_strips:
        if len(strips):
            flats.append(strips.ravel())
            sizes.append(np.full(len(strips), 3))
    face_vertices, sizes = _joined_faces(flats, sizes, warnings)
    attributes = _point_attributes(point_store, face_vertices, warnings)
    mesh = build_mesh(path, points, face_vertices, offsets_from_sizes(sizes),
                      describe=lambda i: f"polygon {i}", **attributes)
    return mesh, warnings


def _grid_cells(cells, types: np.ndarray, skipped: dict) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    connectivity, offsets = cells
    sizes = np.diff(offsets)
    surface = np.isin(types, (_VTK_TRIANGLE, _VTK_POLYGON, _VTK_QUAD, _VTK_PIXEL))
    keep_corner = np.repeat(surface, sizes)
    flat = connectivity[keep_corner].copy()
    kept_sizes = sizes[surface]
    pixel = types[surface] == _VTK_PIXEL
    if pixel.any():  # pixel corners are in raster order: make them a polygon loop
        starts = offsets_from_sizes(kept_sizes)[:-1][pixel]
        flat[starts + 2], flat[starts + 3] = flat[starts + 3].copy(), flat[starts + 2].copy()
    strip_cells = np.flatnonzero(types == _VTK_STRIP)
    strips = _strip_triangles_selected(connectivity, offsets, strip_cells)
    other = ~surface & ~np.isin(types, (_VTK_VERTEX, _VTK_POLY_VERTEX, _VTK_STRIP))
    if other.any():
        skipped["non-surface"] = int(other.sum())
    return (flat, offsets_from_sizes(kept_sizes)), strips


def _strip_triangles_selected(connectivity, offsets, selected) -> np.ndarray:
    parts = [_strip_triangles(connectivity[offsets[i]:offsets[i + 1]], np.array([0, offsets[i + 1] - offsets[i]]))
             for i in selected]
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)


def _point_attributes(store: dict, face_vertices: np.ndarray, warnings: list[str]) -> dict:
    attributes: dict = {}
    colors = store.get("colors")
    if colors is None and "scalars" in store:
        _, type_name, values = store["scalars"]
        if type_name == "unsigned_char" and values.ndim == 2 and values.shape[1] in (3, 4):
            colors = values.astype(np.float64) / 255.0
    if colors is not None:
        attributes["colors"] = np.clip(np.nan_to_num(np.asarray(colors, dtype=np.float64)), 0.0, 1.0)
    normals = store.get("normals")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if np.isfinite(normals).all():
            attributes["vertex_normals"] = normals
        else:
            warnings.append("ignored normals with NaN or infinite values")
    uvs = store.get("uvs")
    if uvs is not None and len(face_vertices):
        attributes["uvs"] = np.asarray(uvs, dtype=np.float64)
        attributes["face_uvs"] = face_vertices.copy()
    return attributes


# ---------------------------------------------------------------------------- legacy writing

def format_vtk(mesh: Mesh, binary: bool = True, title: str = "faceapp mesh") -> bytes:
    """Legacy VTK 5.1 POLYDATA bytes (big-endian binary unless ``binary=False``)."""
    from faceapp.io.gltf import _per_vertex_uvs

    out = [b"# vtk DataFile Version 5.1\n", title.encode("ascii", "replace")[:255] + b"\n",
           b"BINARY\n" if binary else b"ASCII\n", b"DATASET POLYDATA\n"]

    def block(values: np.ndarray, code: str) -> bytes:
        if binary:
            return np.ascontiguousarray(values, dtype=code).tobytes() + b"\n"
        flat = np.asarray(values).reshape(-1)
        text = " ".join(map(repr, flat.tolist())) if flat.dtype.kind == "f" else " ".join(map(str, flat.tolist()))
        return text.encode("ascii") + b"\n"

    n = mesh.n_vertices
    out.append(f"POINTS {n} double\n".encode())
    out.append(block(mesh.vertices, ">f8"))
    if mesh.is_points:
        section, connectivity, offsets = "VERTICES", np.arange(n), np.arange(n + 1)
    else:
        section, connectivity, offsets = "POLYGONS", mesh.face_vertices, mesh.face_offsets
    out.append(f"{section} {len(offsets)} {len(connectivity)}\n".encode())
    out.append(b"OFFSETS vtktypeint64\n" + block(offsets, ">i8"))
    out.append(b"CONNECTIVITY vtktypeint64\n" + block(connectivity, ">i8"))
    uv = _per_vertex_uvs(mesh)
    if mesh.colors is not None or mesh.vertex_normals is not None or uv is not None:
        out.append(f"POINT_DATA {n}\n".encode())
    if mesh.colors is not None:
        out.append(f"COLOR_SCALARS colors {mesh.colors.shape[1]}\n".encode())
        if binary:
            out.append(np.round(np.clip(mesh.colors, 0, 1) * 255).astype(np.uint8).tobytes() + b"\n")
        else:
            out.append(block(mesh.colors, ">f8"))
    if mesh.vertex_normals is not None:
        out.append(b"NORMALS normals double\n" + block(mesh.vertex_normals, ">f8"))
    if uv is not None:
        out.append(b"TEXTURE_COORDINATES uv 2 double\n" + block(uv, ">f8"))
    return b"".join(out)


def write_vtk(mesh: Mesh, path, fmt: str = "vtk", binary: bool = True) -> list[str]:
    """Write ``mesh`` as a legacy VTK 5.1 POLYDATA file; returns what it cannot hold."""
    from faceapp.io.gltf import _per_vertex_uvs

    warnings = []
    if mesh.face_uvs is not None and _per_vertex_uvs(mesh) is None:
        warnings.append("UVs not written: they differ between the corners of a vertex (VTK stores one per point)")
    if mesh.colors is not None and binary:
        warnings.append("colours rounded to 8 bits")
    Path(path).write_bytes(format_vtk(mesh, binary=binary))
    return warnings


# ---------------------------------------------------------------------------- XML PolyData (.vtp)

_PIECE = re.compile(rb"<Piece\b([^>]*)>")
_ATTRIBUTE = re.compile(rb'(\w+)\s*=\s*"([^"]*)"')


def _vtk_array(array) -> np.ndarray | None:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    return None if array is None else np.array(vtk_to_numpy(array))


def read_vtp(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read VTK XML PolyData through VTK's reader, after checking the declared sizes."""
    head = data[:1 << 16]
    if b"<VTKFile" not in head:
        raise MeshFormatError(path, "not a VTK XML file (no <VTKFile> element)")
    if b'type="PolyData"' not in head:
        raise MeshFormatError(path, "the VTK XML file is not PolyData")
    pieces = _PIECE.findall(data[:1 << 20])
    if not pieces:
        raise MeshFormatError(path, "the VTK XML file has no <Piece>")
    declared = 0
    for piece in pieces:
        fields = {k.decode(): v.decode("latin-1") for k, v in _ATTRIBUTE.findall(piece)}
        for key in ("NumberOfPoints", "NumberOfVerts", "NumberOfPolys", "NumberOfStrips", "NumberOfLines"):
            value = fields.get(key, "0")
            if not value.isdigit():
                raise MeshFormatError(path, f"bad {key}={value[:20]!r} in <Piece>")
            declared += int(value) * (8 * 3 * 3 if key == "NumberOfPoints" else 8 * 6)
    check_memory(path, declared, "the VTK XML PolyData")
    from vtkmodules.vtkCommonCore import vtkOutputWindow, vtkStringOutputWindow
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    window = vtkStringOutputWindow()
    previous = vtkOutputWindow.GetInstance()
    previous.Register(None)
    vtkOutputWindow.SetInstance(window)
    errors: list[str] = []
    try:
        reader = vtkXMLPolyDataReader()
        reader.AddObserver("ErrorEvent", lambda obj, event: errors.append(event))
        reader.ReadFromInputStringOn()
        reader.SetInputString(data)
        reader.Update()
        message = window.GetOutput().strip()
    finally:
        vtkOutputWindow.SetInstance(previous)
        previous.UnRegister(None)
    polydata = reader.GetOutput()
    if errors or "ERROR" in message or reader.GetErrorCode():
        reason = next((line.strip() for line in message.splitlines() if line.strip() and "ERROR" not in line
                       and not line.startswith("vtk")), "VTK could not read it")
        raise MeshFormatError(path, f"unreadable VTK XML PolyData ({reason[:100]})")
    points = polydata.GetPoints()
    if points is None or polydata.GetNumberOfPoints() == 0:
        raise EmptyMeshError(path, "the VTK XML file has no points")
    vertices = _vtk_array(points.GetData()).astype(np.float64).reshape(-1, 3)
    flats, sizes, warnings = [], [], []
    polys = polydata.GetPolys()
    if polys is not None and polys.GetNumberOfCells():
        offsets = _vtk_array(polys.GetOffsetsArray()).astype(np.int64)
        flats.append(_vtk_array(polys.GetConnectivityArray()).astype(np.int64))
        sizes.append(np.diff(offsets))
    strips = polydata.GetStrips()
    if strips is not None and strips.GetNumberOfCells():
        triangles = _strip_triangles(_vtk_array(strips.GetConnectivityArray()).astype(np.int64),
                                     _vtk_array(strips.GetOffsetsArray()).astype(np.int64))
        flats.append(triangles.ravel())
        sizes.append(np.full(len(triangles), 3))
    if polydata.GetLines() is not None and polydata.GetLines().GetNumberOfCells():
        warnings.append(f"skipped {polydata.GetLines().GetNumberOfCells()} line cell(s)")
    face_vertices, sizes = _joined_faces(flats, sizes, warnings)
    point_data = polydata.GetPointData()
    store: dict = {}
    scalars = point_data.GetScalars()
    if scalars is not None and scalars.GetNumberOfComponents() in (3, 4) and scalars.GetDataTypeSize() == 1:
        store["colors"] = _vtk_array(scalars).astype(np.float64).reshape(len(vertices), -1) / 255.0
    if point_data.GetNormals() is not None:
        store["normals"] = _vtk_array(point_data.GetNormals()).reshape(len(vertices), 3)
    tcoords = point_data.GetTCoords()
    if tcoords is not None and tcoords.GetNumberOfComponents() == 2:
        store["uvs"] = _vtk_array(tcoords).reshape(len(vertices), 2)
    attributes = _point_attributes(store, face_vertices, warnings)
    mesh = build_mesh(path, vertices, face_vertices, offsets_from_sizes(sizes),
                      describe=lambda i: f"polygon {i}", **attributes)
    return mesh, warnings


def write_vtp(mesh: Mesh, path, fmt: str = "vtp", binary: bool = True) -> list[str]:
    """Write ``mesh`` as VTK XML PolyData through VTK's writer (zlib-compressed binary by default)."""
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    from faceapp.io.gltf import _per_vertex_uvs

    warnings = []
    polydata = vtkPolyData()
    points = vtkPoints()
    points.SetData(numpy_to_vtk(np.ascontiguousarray(mesh.vertices), deep=True))
    polydata.SetPoints(points)
    cells = vtkCellArray()
    if mesh.is_points:
        offsets, connectivity = np.arange(mesh.n_vertices + 1), np.arange(mesh.n_vertices)
    else:
        offsets, connectivity = mesh.face_offsets, mesh.face_vertices
    cells.SetData(numpy_to_vtkIdTypeArray(np.ascontiguousarray(offsets, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(connectivity, dtype=np.int64), deep=True))
    if mesh.is_points:
        polydata.SetVerts(cells)
    else:
        polydata.SetPolys(cells)
    if mesh.colors is not None:
        colors = numpy_to_vtk(np.round(np.clip(mesh.colors, 0, 1) * 255).astype(np.uint8), deep=True)
        colors.SetName("colors")
        polydata.GetPointData().SetScalars(colors)
        warnings.append("colours rounded to 8 bits")
    if mesh.vertex_normals is not None:
        normals = numpy_to_vtk(np.ascontiguousarray(mesh.vertex_normals), deep=True)
        normals.SetName("normals")
        polydata.GetPointData().SetNormals(normals)
    uv = _per_vertex_uvs(mesh)
    if uv is not None:
        tcoords = numpy_to_vtk(np.ascontiguousarray(uv), deep=True)
        tcoords.SetName("uv")
        polydata.GetPointData().SetTCoords(tcoords)
    elif mesh.face_uvs is not None:
        warnings.append("UVs not written: they differ between the corners of a vertex (VTK stores one per point)")
    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(polydata)
    if binary:
        writer.SetDataModeToBinary()
    else:
        writer.SetDataModeToAscii()
    if not writer.Write():
        raise MeshWriteError(f"{path}: VTK could not write the file")
    return warnings


def _joined_faces(flats, sizes, warnings) -> tuple[np.ndarray, np.ndarray]:
    """(flat corner indices, (f,) corner counts) of the faces gathered per cell block, faces with
    fewer than 3 corners dropped (with a warning)."""
    face_vertices = np.concatenate(flats) if flats else np.zeros(0, np.int64)
    sizes = np.concatenate(sizes) if sizes else np.zeros(0, np.int64)
    small = sizes < 3
    if small.any():
        warnings.append(f"dropped {int(small.sum())} degenerate face(s) with fewer than 3 corners")
        face_vertices, sizes = face_vertices[np.repeat(~small, sizes)], sizes[~small]
    return face_vertices, sizes
