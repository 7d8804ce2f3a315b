"""PLY (Stanford polygon file) reading and writing: ASCII and binary (both byte orders).

Meshes with polygons of any size and point clouds (a PLY without faces), per-vertex
colours, normals and texture coordinates, per-corner ``texcoord`` lists (MeshLab style),
and ``comment TextureFile`` are read in file order. Other elements are skipped.

Written here rather than with ``plyfile`` because faceapp needs, before anything is
allocated, a check of every count in the header against the bytes that follow (absurd or
wrong counts are errors, not multi-gigabyte allocations), one-line errors naming the
element, and vectorised reading of mixed triangle/quad faces.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, MeshFormatError, TruncatedMeshError
from faceapp.io.memory import check_memory, format_bytes
from faceapp.io.validation import as_indices, build_mesh, offsets_from_sizes, parse_numbers

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 20
_COLOR_NAMES = (("red", "green", "blue", "alpha"), ("r", "g", "b", "a"),
                ("diffuse_red", "diffuse_green", "diffuse_blue", "diffuse_alpha"))
_UV_NAMES = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


@dataclass
class PlyProperty:
    name: str
    dtype: str                      # numpy type code of the value (or of list items)
    count_dtype: str | None = None  # numpy type code of the list length, None for scalars


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)


@dataclass
class PlyHeader:
    format: str
    elements: list[PlyElement]
    comments: list[str]
    body_start: int


def parse_ply_header(data: bytes, path) -> PlyHeader:
    """The header of PLY ``data``; MeshFormatError for anything malformed."""
    if not data.startswith(b"ply"):
        raise MeshFormatError(path, "not a PLY file (no 'ply' signature)")
    end = data.find(b"end_header", 0, _MAX_HEADER)
    if end < 0:
        raise MeshFormatError(path, "PLY header has no 'end_header' line")
    body = end + len(b"end_header")
    while body < len(data) and data[body:body + 1] in (b" ", b"\t"):
        body += 1
    if data[body:body + 2] == b"\r\n":
        body += 2
    elif data[body:body + 1] in (b"\n", b"\r"):
        body += 1
    elif body < len(data):
        raise MeshFormatError(path, "PLY 'end_header' is not followed by a line end")
    lines = data[:end].decode("latin-1").replace("\r", "\n").split("\n")
    fmt = None
    elements: list[PlyElement] = []
    comments: list[str] = []
    for number, line in enumerate(lines[1:], start=2):
        tokens = line.split()
        if not tokens:
            continue
        head = tokens[0]
        if head == "format":
            if len(tokens) < 2 or tokens[1] not in _FORMATS:
                raise MeshFormatError(path, f"PLY header line {number}: unknown format {' '.join(tokens[1:])[:40]!r}")
            fmt = tokens[1]
        elif head in ("comment", "obj_info"):
            comments.append(line.split(None, 1)[1] if len(tokens) > 1 else "")
        elif head == "element":
            if len(tokens) != 3 or not tokens[2].isdigit():
                raise MeshFormatError(path, f"PLY header line {number}: bad element line {line.strip()[:60]!r}")
            elements.append(PlyElement(tokens[1], int(tokens[2])))
        elif head == "property":
            if not elements:
                raise MeshFormatError(path, f"PLY header line {number}: property before any element")
            if len(tokens) == 5 and tokens[1] == "list":
                count_type, item_type = _TYPES.get(tokens[2]), _TYPES.get(tokens[3])
                if count_type is None or item_type is None or count_type[0] == "f":
                    raise MeshFormatError(path, f"PLY header line {number}: bad list types {tokens[2]!r} {tokens[3]!r}")
                elements[-1].properties.append(PlyProperty(tokens[4], item_type, count_type))
            elif len(tokens) == 3 and tokens[1] in _TYPES:
                elements[-1].properties.append(PlyProperty(tokens[2], _TYPES[tokens[1]]))
            else:
                raise MeshFormatError(path, f"PLY header line {number}: bad property line {line.strip()[:60]!r}")
        else:
            raise MeshFormatError(path, f"PLY header line {number}: unknown keyword {head[:20]!r}")
    if fmt is None:
        raise MeshFormatError(path, "PLY header has no 'format' line")
    for element in elements:
        if element.count and not element.properties:
            raise MeshFormatError(path, f"PLY element {element.name!r} has rows but no properties")
    return PlyHeader(fmt, elements, comments, body)


# ---------------------------------------------------------------------------- body reading
# An element is read into {property name: array} for scalars and
# {property name: (flat items, (rows + 1,) offsets)} for lists.

def _truncated(path, element: PlyElement, need, have, unit: str):
    return TruncatedMeshError(
        path, f"PLY element {element.name!r} declares {element.count} rows needing at least "
              f"{need} {unit}, but only {have} remain (truncated file or wrong count)")


def _gather(data: bytes, starts: np.ndarray, counts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Items of ``counts[i]`` values of ``dtype`` beginning at byte ``starts[i]`` of ``data``, flat."""
    size = dtype.itemsize
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype)
    first = np.repeat(starts, counts)
    within = np.arange(total) - np.repeat(offsets_from_sizes(counts)[:-1], counts)
    positions = (first + within * size)[:, None] + np.arange(size)
    raw = np.frombuffer(data, np.uint8)[positions.ravel()]
    return raw.view(dtype)


def _read_binary_element(data: bytes, pos: int, element: PlyElement, order: str, path):
    props, count = element.properties, element.count
    remaining = len(data) - pos
    min_row = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in props)
    if count * min_row > remaining:
        raise _truncated(path, element, format_bytes(count * min_row), format_bytes(remaining), "")
    if all(p.count_dtype is None for p in props):
        dtype = np.dtype([(f"p{i}", order + p.dtype) for i, p in enumerate(props)])
        rows = np.frombuffer(data, dtype, count, pos)
        return {p.name: rows[f"p{i}"] for i, p in enumerate(props)}, pos + count * dtype.itemsize
    if count == 0:
        return {p.name: (np.zeros(0, p.dtype), np.zeros(1, np.int64)) if p.count_dtype else np.zeros(0, p.dtype)
                for p in props}, pos
    # fast path: every row has the list lengths of the first row
    fields, cursor, first_counts = [], pos, {}
    for i, p in enumerate(props):
        if p.count_dtype is None:
            fields.append((f"p{i}", order + p.dtype))
            cursor += np.dtype(p.dtype).itemsize
            continue
        count_type = np.dtype(order + p.count_dtype)
        if cursor + count_type.itemsize > len(data):
            raise _truncated(path, element, format_bytes(count * min_row), format_bytes(remaining), "")
        n = int(np.frombuffer(data, count_type, 1, cursor)[0])
        if n < 0:
            raise MeshFormatError(path, f"PLY element {element.name!r} row 0: negative list length {n}")
        first_counts[i] = n
        fields.append((f"c{i}", count_type))
        fields.append((f"p{i}", order + p.dtype, (n,)))
        cursor += count_type.itemsize + n * np.dtype(p.dtype).itemsize
    dtype = np.dtype(fields)
    if count * dtype.itemsize <= remaining:
        rows = np.frombuffer(data, dtype, count, pos)
        if all(np.all(rows[f"c{i}"] == n) for i, n in first_counts.items()):
            columns = {}
            for i, p in enumerate(props):
                if p.count_dtype is None:
                    columns[p.name] = rows[f"p{i}"]
                else:
                    n = first_counts[i]
                    columns[p.name] = (rows[f"p{i}"].reshape(-1), np.arange(count + 1, dtype=np.int64) * n)
            return columns, pos + count * dtype.itemsize
    return _read_binary_rows(data, pos, element, order, path)


def _read_binary_rows(data: bytes, pos: int, element: PlyElement, order: str, path):
    """Row by row, for lists whose lengths vary (mixed polygons)."""
    props = element.properties
    formats = [struct.Struct(order + _STRUCT_CODES[p.count_dtype or p.dtype]) for p in props]
    item_sizes = [np.dtype(p.dtype).itemsize for p in props]
    scalars = {i: [] for i, p in enumerate(props) if p.count_dtype is None}
    starts = {i: [] for i, p in enumerate(props) if p.count_dtype is not None}
    lengths = {i: [] for i in starts}
    end = len(data)
    for row in range(element.count):
        for i, unpack in enumerate(formats):
            if pos + unpack.size > end:
                raise TruncatedMeshError(path, f"PLY element {element.name!r} ends at row {row} of {element.count}")
            value = unpack.unpack_from(data, pos)[0]
            pos += unpack.size
            if i in scalars:
                scalars[i].append(value)
                continue
            if value < 0:
                raise MeshFormatError(path, f"PLY element {element.name!r} row {row}: negative list length {value}")
            starts[i].append(pos)
            lengths[i].append(value)
            pos += value * item_sizes[i]
            if pos > end:
                raise TruncatedMeshError(path, f"PLY element {element.name!r} ends at row {row} of {element.count}")
    columns = {}
    for i, p in enumerate(props):
        if i in scalars:
            columns[p.name] = np.array(scalars[i], dtype=p.dtype)
        else:
            counts = np.array(lengths[i], dtype=np.int64)
            columns[p.name] = (_gather(data, np.array(starts[i], dtype=np.int64), counts, np.dtype(order + p.dtype)),
                               offsets_from_sizes(counts))
    return columns, pos


def _whole(value) -> bool:
    """True for a finite, non-negative whole number (a list length)."""
    return bool(np.isfinite(value) and value >= 0 and value == np.floor(value) and value < 2**31)


def _read_ascii_element(values: np.ndarray, pos: int, element: PlyElement, path):
    props, count = element.properties, element.count
    remaining = len(values) - pos
    min_row = len(props)
    if count * min_row > remaining:
        raise _truncated(path, element, count * min_row, remaining, "numbers")
    if all(p.count_dtype is None for p in props):
        rows = values[pos:pos + count * len(props)].reshape(count, len(props))
        return {p.name: rows[:, i] for i, p in enumerate(props)}, pos + count * len(props)
    # fast path: every row has the list lengths of the first row
    layout, cursor = [], pos
    for p in props:
        if p.count_dtype is None:
            layout.append(1)
            cursor += 1
        else:
            n = values[cursor] if cursor < len(values) else -1
            if not _whole(n):
                raise MeshFormatError(path, f"PLY element {element.name!r} row 0: bad list length {n!r}")
            layout.append(1 + int(n))
            cursor += 1 + int(n)
    width = sum(layout)
    if count and count * width <= remaining:
        rows = values[pos:pos + count * width].reshape(count, width)
        columns, column = {}, 0
        uniform = True
        for p, size in zip(props, layout):
            if p.count_dtype is not None and not np.all(rows[:, column] == size - 1):
                uniform = False
                break
            column += size
        if uniform:
            column = 0
            for p, size in zip(props, layout):
                if p.count_dtype is None:
                    columns[p.name] = rows[:, column]
                else:
                    columns[p.name] = (rows[:, column + 1:column + size].reshape(-1),
                                       np.arange(count + 1, dtype=np.int64) * (size - 1))
                column += size
            return columns, pos + count * width
    # row by row
    scalars = {i: [] for i, p in enumerate(props) if p.count_dtype is None}
    starts = {i: [] for i, p in enumerate(props) if p.count_dtype is not None}
    lengths = {i: [] for i in starts}
    end = len(values)
    for row in range(count):
        for i in range(len(props)):
            if pos >= end:
                raise TruncatedMeshError(path, f"PLY element {element.name!r} ends at row {row} of {count}")
            value = values[pos]
            pos += 1
            if i in scalars:
                scalars[i].append(value)
                continue
            if not _whole(value):
                raise MeshFormatError(path, f"PLY element {element.name!r} row {row}: bad list length {value!r}")
            n = int(value)
            if pos + n > end:
                raise TruncatedMeshError(path, f"PLY element {element.name!r} ends at row {row} of {count}")
            starts[i].append(pos)
            lengths[i].append(n)
            pos += n
    columns = {}
    for i, p in enumerate(props):
        if i in scalars:
            columns[p.name] = np.array(scalars[i], dtype=np.float64)
        else:
            counts = np.array(lengths[i], dtype=np.int64)
            first = np.repeat(np.array(starts[i], dtype=np.int64), counts)
            within = np.arange(int(counts.sum())) - np.repeat(offsets_from_sizes(counts)[:-1], counts)
            columns[p.name] = (values[first + within], offsets_from_sizes(counts))
    return columns, pos


def read_ply_elements(data: bytes, path) -> tuple[PlyHeader, dict[str, dict], list[str]]:
    """Header, every element's columns and warnings of PLY ``data``."""
    header = parse_ply_header(data, path)
    warnings: list[str] = []
    order = _FORMATS[header.format]
    body = len(data) - header.body_start
    for element in header.elements:  # the counts must fit the file before anything is allocated
        if order is None:
            need = element.count * len(element.properties) * 2 - 1
        else:
            need = element.count * sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in element.properties)
        if need > body:
            raise _truncated(path, element, format_bytes(need), format_bytes(max(body, 0)), "")
    estimate = sum(e.count * max(len(e.properties), 1) * 8 for e in header.elements)
    check_memory(path, estimate, "the PLY header's elements")
    elements: dict[str, dict] = {}
    if order is None:
        values = parse_numbers(path, data[header.body_start:], "PLY data",
                               line_offset=data[:header.body_start].count(b"\n"))
        pos = 0
        for element in header.elements:
            elements[element.name], pos = _read_ascii_element(values, pos, element, path)
        if pos < len(values):
            warnings.append(f"ignored {len(values) - pos} number(s) after the last PLY element")
    else:
        pos = header.body_start
        for element in header.elements:
            elements[element.name], pos = _read_binary_element(data, pos, element, order, path)
        if pos < len(data) and data[pos:].strip():
            warnings.append(f"ignored {len(data) - pos} byte(s) after the last PLY element")
    return header, elements, warnings


def _color_columns(vertex: dict, element: PlyElement):
    types = {p.name: p.dtype for p in element.properties}
    for names in _COLOR_NAMES:
        if all(n in vertex for n in names[:3]):
            chosen = [n for n in names if n in vertex]
            colors = np.stack([np.asarray(vertex[n], dtype=np.float64) for n in chosen], axis=1)
            kinds = {types[n] for n in chosen}
            if all(k[0] in "iu" for k in kinds):
                colors = colors / float(max(np.iinfo(np.dtype(k)).max for k in kinds))
            elif np.nanmax(colors, initial=0.0) > 1.0:
                colors = colors / 255.0
            return np.clip(np.nan_to_num(colors), 0.0, 1.0)
    return None


def read_ply(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read PLY file content into a Mesh (a point cloud when there are no faces)."""
    header, elements, warnings = read_ply_elements(data, path)
    by_name = {e.name: e for e in header.elements}
    if "vertex" not in elements:
        raise EmptyMeshError(path, "PLY file has no 'vertex' element")
    vertex = elements["vertex"]
    if by_name["vertex"].count == 0:
        raise EmptyMeshError(path, "PLY file has no vertices")
    missing = [c for c in "xyz" if c not in vertex or isinstance(vertex[c], tuple)]
    if missing:
        raise MeshFormatError(path, f"PLY vertex element has no {'/'.join(missing)} property")
    vertices = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"], axis=1)
    attributes: dict = {}
    colors = _color_columns(vertex, by_name["vertex"])
    if colors is not None:
        attributes["colors"] = colors
    if all(n in vertex and not isinstance(vertex[n], tuple) for n in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(vertex[n], dtype=np.float64) for n in ("nx", "ny", "nz")], axis=1)
        if np.isfinite(normals).all():
            attributes["vertex_normals"] = normals
        else:
            warnings.append("ignored vertex normals with NaN or infinite values")
    vertex_uv = next((names for names in _UV_NAMES if all(n in vertex and not isinstance(vertex[n], tuple)
                                                           for n in names)), None)
    face_vertices = face_offsets = None
    face = elements.get("face")
    if face:
        lists = {name: value for name, value in face.items() if isinstance(value, tuple)}
        key = next((k for k in ("vertex_indices", "vertex_index") if k in lists), None)
        if key is None:
            integer_lists = [p.name for p in by_name["face"].properties if p.count_dtype and p.dtype[0] in "iu"]
            key = integer_lists[0] if integer_lists else None
        if key is None and by_name["face"].count:
            raise MeshFormatError(path, "PLY face element has no vertex_indices list")
        if key is not None:
            flat, offsets = lists[key]
            sizes = np.diff(offsets)
            flat = as_indices(path, flat, "a PLY face")
            small = sizes < 3
            if small.any():
                warnings.append(f"dropped {int(small.sum())} degenerate face(s) with fewer than 3 corners")
                keep_corner = np.repeat(~small, sizes)
                flat, sizes = flat[keep_corner], sizes[~small]
            face_vertices, face_offsets = flat, offsets_from_sizes(sizes)
            texcoord = lists.get("texcoord")
            if texcoord is not None and not small.any():
                uv_flat, uv_offsets = texcoord
                if np.array_equal(np.diff(uv_offsets), 2 * sizes):
                    attributes["uvs"] = np.asarray(uv_flat, dtype=np.float64).reshape(-1, 2)
                    attributes["face_uvs"] = np.arange(len(face_vertices), dtype=np.int64)
                    vertex_uv = None
                else:
                    warnings.append("ignored per-corner texcoord lists whose lengths do not match the faces")
    if vertex_uv is not None and face_vertices is not None and len(face_vertices):
        attributes["uvs"] = np.stack([np.asarray(vertex[n], dtype=np.float64) for n in vertex_uv], axis=1)
        attributes["face_uvs"] = face_vertices.copy()
    texture = next((c.split(None, 1)[1].strip() for c in header.comments
                    if c.startswith("TextureFile") and len(c.split(None, 1)) > 1), None)
    if texture:
        attributes["texture_path"] = str(Path(path).parent / texture)
    ignored = [e.name for e in header.elements if e.name not in ("vertex", "face") and e.count]
    if ignored:
        warnings.append(f"ignored PLY element(s) {', '.join(ignored)}")
    mesh = build_mesh(path, vertices, face_vertices, face_offsets,
                      describe=lambda i: f"face {i}", **attributes)
    return mesh, warnings


# ---------------------------------------------------------------------------- writing

def _scatter(buffer: np.ndarray, positions: np.ndarray, values: np.ndarray) -> None:
    """Write ``values`` (m,) as raw bytes into ``buffer`` (uint8) starting at ``positions`` (m,)."""
    if len(values) == 0:
        return
    raw = np.ascontiguousarray(values).view(np.uint8).reshape(len(values), -1)
    buffer[positions[:, None] + np.arange(raw.shape[1])] = raw


def format_ply(mesh: Mesh, binary: bool = True, comments=()) -> bytes:
    """PLY bytes for ``mesh``: double x/y/z, normals, uchar colours, polygon faces, per-corner texcoords."""
    n = mesh.n_vertices
    vertex_fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if mesh.vertex_normals is not None:
        vertex_fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    color_names = ("red", "green", "blue", "alpha")
    if mesh.colors is not None:
        vertex_fields += [(name, "u1") for name in color_names[:mesh.colors.shape[1]]]
    rows = np.zeros(n, dtype=np.dtype(vertex_fields))
    for i, c in enumerate("xyz"):
        rows[c] = mesh.vertices[:, i]
    if mesh.vertex_normals is not None:
        for i, c in enumerate(("nx", "ny", "nz")):
            rows[c] = mesh.vertex_normals[:, i]
    if mesh.colors is not None:
        quantised = np.round(np.clip(mesh.colors, 0, 1) * 255).astype(np.uint8)
        for i in range(mesh.colors.shape[1]):
            rows[color_names[i]] = quantised[:, i]
    sizes = mesh.face_sizes
    count_type = "uchar" if (len(sizes) == 0 or sizes.max() <= 255) else "uint"
    has_uv = mesh.face_uvs is not None and mesh.uvs is not None and not mesh.is_points
    lines = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    lines += [f"comment {c}" for c in comments]
    if mesh.texture_path:
        lines.append(f"comment TextureFile {mesh.texture_path}")
    lines.append(f"element vertex {n}")
    names = {"<f8": "double", "u1": "uchar"}
    lines += [f"property {names[t]} {name}" for name, t in vertex_fields]
    if not mesh.is_points:
        lines.append(f"element face {mesh.n_faces}")
        lines.append(f"property list {count_type} int vertex_indices")
        if has_uv:
            lines.append("property list uchar float texcoord")
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii")
    corner_uv = None
    if has_uv:
        corner_uv = np.where((mesh.face_uvs >= 0)[:, None], mesh.uvs[np.maximum(mesh.face_uvs, 0)], 0.0)
    if not binary:
        body = []
        values = [rows[name].astype(np.float64) if t == "<f8" else rows[name].astype(np.int64)
                  for name, t in vertex_fields]
        for row in zip(*[v.tolist() for v in values]):
            body.append(" ".join(map(repr, row)))
        text = "\n".join(body) + ("\n" if body else "")
        if not mesh.is_points:
            fv = mesh.face_vertices.tolist()
            offsets = mesh.face_offsets.tolist()
            uv = corner_uv.astype(np.float32).tolist() if corner_uv is not None else None
            face_lines = []
            for i in range(mesh.n_faces):
                a, b = offsets[i], offsets[i + 1]
                line = f"{b - a} " + " ".join(map(str, fv[a:b]))
                if uv is not None:
                    line += f" {2 * (b - a)} " + " ".join(repr(float(np.float32(x))) for pair in uv[a:b] for x in pair)
                face_lines.append(line)
            text += "\n".join(face_lines) + "\n"
        return head + text.encode("ascii")
    parts = [head, rows.tobytes()]
    if not mesh.is_points:
        count_size = 1 if count_type == "uchar" else 4
        record = count_size + 4 * sizes + ((1 + 8 * sizes) if has_uv else 0)
        starts = offsets_from_sizes(record)
        buffer = np.zeros(int(starts[-1]), dtype=np.uint8)
        face_start = starts[:-1]
        _scatter(buffer, face_start, sizes.astype("u1" if count_size == 1 else "<u4"))
        corner_face = np.repeat(np.arange(mesh.n_faces), sizes)
        within = np.arange(len(mesh.face_vertices)) - np.repeat(mesh.face_offsets[:-1], sizes)
        _scatter(buffer, face_start[corner_face] + count_size + 4 * within, mesh.face_vertices.astype("<i4"))
        if has_uv:
            uv_start = face_start + count_size + 4 * sizes
            _scatter(buffer, uv_start, (2 * sizes).astype("u1"))
            corner_base = uv_start[corner_face] + 1 + 8 * within
            _scatter(buffer, corner_base, corner_uv[:, 0].astype("<f4"))
            _scatter(buffer, corner_base + 4, corner_uv[:, 1].astype("<f4"))
        parts.append(buffer.tobytes())
    return b"".join(parts)


def write_ply(mesh: Mesh, path, fmt: str = "ply", binary: bool = True, comments=()) -> list[str]:
    """Write ``mesh`` as PLY to ``path`` (binary little-endian unless ``binary=False``)."""
    from faceapp.errors import MeshWriteError

    warnings = []
    if mesh.face_uvs is not None and not mesh.is_points and mesh.face_sizes.max() > 127:
        raise MeshWriteError(f"{path}: a face with more than 127 corners cannot carry PLY texcoords")
    if mesh.colors is not None and mesh.colors.size and not np.allclose(mesh.colors * 255, np.round(mesh.colors * 255), atol=1e-6):
        warnings.append("colours rounded to 8 bits")
    Path(path).write_bytes(format_ply(mesh, binary=binary, comments=comments))
    return warnings
