"""OFF (Object File Format) reading and writing, with the COFF / NOFF / STOFF variants.

The header keyword's prefixes say what each vertex line carries after x y z: ``ST``
texture coordinates, ``C`` a colour, ``N`` a normal (read in the order x y z [nx ny nz]
[r g b [a]] [s t]). Face lines are ``n i1 .. in`` optionally followed by a colour (ignored).
Binary OFF and 4D/nD variants are refused with a clear error.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import EmptyMeshError, MeshFormatError, TruncatedMeshError
from faceapp.io.memory import check_memory
from faceapp.io.validation import as_indices, build_mesh, decode_text, offsets_from_sizes, parse_numbers

_KEYWORD = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")


def _content_lines(text: str) -> list[tuple[int, str]]:
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if line:
            out.append((number, line))
    return out


def read_off(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read OFF content into a Mesh (a point cloud when it has no faces)."""
    text, warnings = decode_text(path, data, "OFF")
    lines = _content_lines(text)
    if not lines:
        raise EmptyMeshError(path, "the OFF file has no content")
    number, first = lines[0]
    tokens = first.split()
    match = _KEYWORD.match(tokens[0])
    if not match:
        raise MeshFormatError(path, f"line {number}: expected an OFF keyword, got {tokens[0][:20]!r}")
    has_st, has_c, has_n, four, n_dim = match.groups()
    if four or n_dim:
        raise MeshFormatError(path, f"line {number}: {tokens[0]} (non-3D OFF) is not supported")
    rest = tokens[1:]
    if rest and rest[0].upper() == "BINARY":
        raise MeshFormatError(path, "binary OFF is not supported; save it as ASCII OFF or PLY")
    index = 1
    if len(rest) < 3:
        if len(lines) < 2:
            raise TruncatedMeshError(path, "the OFF file ends before its counts line")
        number, counts_line = lines[1]
        rest = counts_line.split()
        index = 2
    try:
        n_vertices, n_faces = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise MeshFormatError(path, f"line {number}: expected 'vertices faces edges' counts, got {' '.join(rest)[:40]!r}") from None
    if n_vertices < 0 or n_faces < 0:
        raise MeshFormatError(path, f"line {number}: negative counts")
    if n_vertices == 0:
        raise EmptyMeshError(path, "the OFF file declares 0 vertices")
    available = len(lines) - index
    if n_vertices + n_faces > available:
        raise TruncatedMeshError(path, f"the OFF header declares {n_vertices} vertices and {n_faces} faces, "
                                       f"but only {available} lines follow")
    check_memory(path, (n_vertices * 12 + n_faces * 6) * 8, "the OFF vertices and faces")
    width = 3 + (3 if has_n else 0) + (2 if has_st else 0)
    vertex_lines = lines[index:index + n_vertices]
    per_line = np.array([len(line.split()) for _, line in vertex_lines])
    color_width = 0
    if has_c:
        extra = per_line - width
        color_width = int(extra.min())
        if color_width not in (3, 4) and color_width != 1:
            raise MeshFormatError(path, f"line {vertex_lines[int(np.argmin(extra))][0]}: a COFF vertex needs a colour")
        if color_width == 1:
            color_width = 0
            warnings.append("ignored colour-map indices on the vertices")
    short = per_line < width + color_width
    if short.any():
        bad = vertex_lines[int(np.argmax(short))]
        raise MeshFormatError(path, f"line {bad[0]}: expected {width + color_width} numbers on a vertex line")
    total = width + color_width
    if np.all(per_line == total):
        values = parse_numbers(path, "\n".join(line for _, line in vertex_lines), "OFF vertices",
                               line_offset=vertex_lines[0][0] - 1)
    else:  # some lines carry more (an alpha, a comment-less extra): take the first ``total`` numbers
        values = np.concatenate([parse_numbers(path, line, "OFF vertices", line_offset=num - 1)[:total]
                                 for num, line in vertex_lines])
    values = values.reshape(n_vertices, total)
    vertices = values[:, :3]
    attributes: dict = {}
    column = 3
    if has_n:
        attributes["vertex_normals"] = values[:, column:column + 3]
        column += 3
    if color_width:
        colors = values[:, column:column + color_width]
        if colors.max(initial=0.0) > 1.0:
            colors = colors / 255.0
        attributes["colors"] = np.clip(np.nan_to_num(colors), 0.0, 1.0)
        column += color_width
    vertex_uv = values[:, column:column + 2] if has_st else None
    face_vertices = face_offsets = None
    if n_faces:
        face_lines = lines[index + n_vertices:index + n_vertices + n_faces]
        sizes, corners = [], []
        for num, line in face_lines:
            numbers = line.split()
            try:
                size = int(numbers[0])
            except ValueError:
                raise MeshFormatError(path, f"line {num}: expected a corner count, got {numbers[0][:20]!r}") from None
            if size < 0 or len(numbers) < 1 + size:
                raise MeshFormatError(path, f"line {num}: a face of {size} corners needs {size} indices")
            sizes.append(size)
            corners.append(" ".join(numbers[1:1 + size]))
        flat = as_indices(path, parse_numbers(path, "\n".join(corners), "OFF faces"), "an OFF face")
        sizes = np.array(sizes, dtype=np.int64)
        small = sizes < 3
        if small.any():
            warnings.append(f"dropped {int(small.sum())} degenerate face(s) with fewer than 3 corners")
            flat, sizes = flat[np.repeat(~small, sizes)], sizes[~small]
        face_vertices, face_offsets = flat, offsets_from_sizes(sizes)
        line_of_face = [num for (num, _), keep in zip(face_lines, ~small) if keep]
        if vertex_uv is not None:
            attributes["uvs"] = vertex_uv
            attributes["face_uvs"] = flat.copy()
    else:
        line_of_face = []
    if len(lines) > index + n_vertices + n_faces:
        warnings.append(f"ignored {len(lines) - index - n_vertices - n_faces} line(s) after the OFF faces")
    mesh = build_mesh(path, vertices, face_vertices, face_offsets,
                      describe=lambda i: f"face {i} (line {line_of_face[i]})", **attributes)
    return mesh, warnings


def format_off(mesh: Mesh) -> str:
    """OFF text (COFF with 8-bit colours when the mesh has colours, NOFF with vertex normals)."""
    keyword = ("C" if mesh.colors is not None else "") + ("N" if mesh.vertex_normals is not None else "") + "OFF"
    # the keyword order is [ST][C][N]OFF
    keyword = {"NCOFF": "CNOFF"}.get(keyword, keyword)
    columns = [mesh.vertices]
    if mesh.vertex_normals is not None:
        columns.append(mesh.vertex_normals)
    rows = np.hstack(columns).tolist()
    colors = np.round(np.clip(mesh.colors, 0, 1) * 255).astype(int).tolist() if mesh.colors is not None else None
    n_edges = len(mesh.edges)
    out = [keyword, f"{mesh.n_vertices} {mesh.n_faces} {n_edges}"]
    for i, row in enumerate(rows):
        line = " ".join(map(repr, row))
        if colors is not None:
            line += " " + " ".join(map(str, colors[i]))
        out.append(line)
    fv, offsets = mesh.face_vertices.tolist(), mesh.face_offsets.tolist()
    for i in range(mesh.n_faces):
        a, b = offsets[i], offsets[i + 1]
        out.append(f"{b - a} " + " ".join(map(str, fv[a:b])))
    return "\n".join(out) + "\n"


def write_off(mesh: Mesh, path, fmt: str = "off") -> list[str]:
    """Write ``mesh`` as OFF; returns what OFF cannot hold."""
    warnings = []
    if mesh.face_uvs is not None:
        warnings.append("UVs are not written (OFF holds per-vertex texture coordinates only)")
    if mesh.colors is not None:
        warnings.append("colours rounded to 8 bits")
    Path(path).write_text(format_off(mesh), encoding="utf-8")
    return warnings
