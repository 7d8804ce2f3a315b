"""Wavefront OBJ reading and writing that keeps the file's own vertices.

Every ``v`` line becomes exactly one vertex, in file order; texture coordinates and normals
stay per face corner (``face_uvs``/``face_normals``), groups and materials per face. Common
loaders split vertices at UV seams or per material, which breaks the vertex order every
expression shape of a face model is defined by; this reader never does.

Supported: ``v`` (optionally followed by r g b colours), ``vt``, ``vn``, ``f`` with
``v``, ``v/vt``, ``v//vn`` and ``v/vt/vn`` corners and negative (relative) indices, ``p``
point elements, ``g``/``o``, ``usemtl``, ``mtllib`` (its first ``map_Kd`` becomes the
texture path), ``\\`` line continuations. Lines, curves and other known statements are
ignored; unknown statements are ignored and counted in a warning. Faces with fewer than
three distinct vertices are dropped and counted.
"""

from __future__ import annotations

import numpy as np

from pathlib import Path

from faceapp.core.mesh import Mesh

OBJ_IGNORED = {"s", "l", "vp", "cstype", "deg", "curv", "curv2", "surf", "parm", "trim", "hole",
               "scrv", "sp", "end", "con", "mg", "bevel", "c_interp", "d_interp", "lod",
               "shadow_obj", "trace_obj", "ctech", "stech", "bmat", "step", "maplib", "usemap"}


class ObjParseError(ValueError):
    """A malformed OBJ statement; ``line`` is 1-based."""

    def __init__(self, line: int, reason: str):
        self.line = line
        super().__init__(f"line {line}: {reason}")


class ObjIndexError(ObjParseError):
    """A face or point refers to a vertex, texture coordinate or normal that does not exist."""


def _parse_floats(tokens: list[str], line_number: int, minimum: int, maximum: int) -> list[float]:
    if len(tokens) < minimum:
        raise ObjParseError(line_number, f"expected at least {minimum} numbers, got {len(tokens)}")
    try:
        values = [float(t) for t in tokens[:maximum]]
    except ValueError:
        raise ObjParseError(line_number, f"not a number in {' '.join(tokens[:maximum])!r}") from None
    return values


def _resolve(index_text: str, count: int, line_number: int, what: str) -> int:
    try:
        index = int(index_text)
    except ValueError:
        raise ObjParseError(line_number, f"bad {what} index {index_text!r}") from None
    if index > 0:
        resolved = index - 1
    elif index < 0:
        resolved = count + index
    else:
        raise ObjIndexError(line_number, f"{what} index 0 (OBJ indices start at 1)")
    if not 0 <= resolved < count:
        raise ObjIndexError(line_number, f"{what} index {index} out of range (only {count} defined so far)")
    return resolved


def parse_obj(text: str) -> tuple[Mesh, list[str]]:
    """Parse OBJ text into a :class:`Mesh` and a list of warnings.

    Raises :class:`ObjParseError` with the line number for malformed statements.
    """
    positions: list[list[float]] = []
    colors: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    corner_v: list[int] = []
    corner_vt: list[int] = []
    corner_vn: list[int] = []
    offsets = [0]
    face_group: list[int] = []
    face_material: list[int] = []
    groups: dict[str, int] = {}
    materials: dict[str, int] = {}
    current_group = -1
    current_material = -1
    material_library = None
    point_elements: list[int] = []
    dropped = 0
    unknown: dict[str, int] = {}
    has_vt = has_vn = False

    for line_number, raw in _logical_lines(text):
        hash_at = raw.find("#")
        line = raw[:hash_at] if hash_at >= 0 else raw
        tokens = line.split()
        if not tokens:
            continue
        head, rest = tokens[0], tokens[1:]
        if head == "v":
            values = _parse_floats(rest, line_number, 3, 7)
            positions.append(values[:3])
            if len(values) >= 6:
                colors.append(values[3:6])
        elif head == "vt":
            values = _parse_floats(rest, line_number, 1, 2)
            uvs.append(values + [0.0] * (2 - len(values)))
        elif head == "vn":
            normals.append(_parse_floats(rest, line_number, 3, 3))
        elif head == "f":
            if len(rest) < 3:
                raise ObjParseError(line_number, f"a face needs at least 3 corners, got {len(rest)}")
            face_v = []
            for corner in rest:
                parts = corner.split("/")
                if len(parts) > 3:
                    raise ObjParseError(line_number, f"bad face corner {corner!r}")
                face_v.append(_resolve(parts[0], len(positions), line_number, "vertex"))
                vt = _resolve(parts[1], len(uvs), line_number, "texture") if len(parts) > 1 and parts[1] else -1
                vn = _resolve(parts[2], len(normals), line_number, "normal") if len(parts) > 2 and parts[2] else -1
                corner_vt.append(vt)
                corner_vn.append(vn)
                has_vt |= vt >= 0
                has_vn |= vn >= 0
            if len(set(face_v)) < 3:
                dropped += 1
                del corner_vt[len(corner_vt) - len(face_v):]
                del corner_vn[len(corner_vn) - len(face_v):]
                continue
            corner_v.extend(face_v)
            offsets.append(len(corner_v))
            face_group.append(current_group)
            face_material.append(current_material)
        elif head == "p":
            point_elements.extend(_resolve(t, len(positions), line_number, "vertex") for t in rest)
        elif head in ("g", "o"):
            name = " ".join(rest) if rest else "default"
            current_group = groups.setdefault(name, len(groups))
        elif head == "usemtl":
            name = " ".join(rest) if rest else "default"
            current_material = materials.setdefault(name, len(materials))
        elif head == "mtllib":
            material_library = " ".join(rest) if rest else None
        elif head in OBJ_IGNORED:
            continue
        else:
            unknown[head[:20]] = unknown.get(head[:20], 0) + 1

    warnings = []
    if unknown:
        listed = ", ".join(f"{name!r} x{count}" for name, count in list(unknown.items())[:5])
        warnings.append(f"ignored {sum(unknown.values())} unknown statement(s): {listed}")
    if dropped:
        warnings.append(f"dropped {dropped} degenerate face(s) with fewer than 3 distinct vertices")
    vertices = np.array(positions, dtype=np.float64).reshape(-1, 3)
    vertex_colors = None
    if colors and len(colors) == len(positions):
        vertex_colors = np.array(colors, dtype=np.float64)
        if vertex_colors.max(initial=0.0) > 1.0:
            vertex_colors = vertex_colors / 255.0
        vertex_colors = np.clip(vertex_colors, 0.0, 1.0)
    elif colors:
        warnings.append("ignored vertex colours given on only some vertices")
    n_faces = len(offsets) - 1
    mesh = Mesh(
        vertices=vertices,
        face_vertices=np.array(corner_v, dtype=np.int64),
        face_offsets=np.array(offsets, dtype=np.int64),
        uvs=np.array(uvs, dtype=np.float64).reshape(-1, 2) if has_vt else None,
        face_uvs=np.array(corner_vt, dtype=np.int64) if has_vt else None,
        normals=np.array(normals, dtype=np.float64).reshape(-1, 3) if has_vn else None,
        face_normals=np.array(corner_vn, dtype=np.int64) if has_vn else None,
        colors=vertex_colors,
        face_groups=np.array(face_group, dtype=np.int64) if groups and n_faces else None,
        group_names=tuple(groups),
        face_materials=np.array(face_material, dtype=np.int64) if materials and n_faces else None,
        material_names=tuple(materials),
        material_library=material_library,
    )
    if point_elements and n_faces:
        warnings.append("ignored 'p' point elements in a file that also has faces")
    return mesh, warnings


def _logical_lines(text: str):
    """(line number, text) of every statement, joining lines that end with a backslash."""
    pending = None
    start = 0
    for number, line in enumerate(text.splitlines(), start=1):
        if pending is not None:
            line = pending + " " + line
        else:
            start = number
        if line.endswith("\\"):
            pending = line[:-1]
            continue
        pending = None
        yield start, line
    if pending is not None:
        yield start, pending


def _format_rows(prefix: str, rows: np.ndarray) -> str:
    """One line per row; ``repr`` of each float is the shortest text that reads back exactly."""
    if len(rows) == 0:
        return ""
    return "\n".join(prefix + " " + " ".join(map(repr, r)) for r in rows.tolist()) + "\n"


_MAP_OPTION_ARGS = {"-s": 3, "-o": 3, "-t": 3, "-mm": 2}


def material_texture(mtl_text: str, material_names=()) -> str | None:
    """The ``map_Kd`` image of the first of ``material_names`` that has one (else the first in the file)."""
    current = None
    maps: dict[str | None, str] = {}
    for raw in mtl_text.splitlines():
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        if tokens[0] == "newmtl":
            current = " ".join(tokens[1:])
        elif tokens[0] == "map_Kd" and len(tokens) > 1 and current not in maps:
            # options such as "-s 1 1 1" may precede the file name, which is the last token(s)
            words = tokens[1:]
            while words and words[0].startswith("-") and len(words) > 1:
                words = words[1 + _MAP_OPTION_ARGS.get(words[0], 1):]
            if words:
                maps[current] = " ".join(words)
    for name in material_names:
        if name in maps:
            return maps[name]
    return next(iter(maps.values()), None)


def resolve_texture(mesh: Mesh, folder: Path) -> tuple[str | None, list[str]]:
    """Texture image path of an OBJ's material library in ``folder`` and warnings about missing files."""
    if not mesh.material_library:
        return None, []
    library = folder / mesh.material_library
    try:
        text = library.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None, [f"material library {mesh.material_library!r} not found beside the file"]
    image = material_texture(text, mesh.material_names)
    if image is None:
        return None, []
    image_path = folder / image.replace("\\", "/")
    if not image_path.is_file():
        return str(image_path), [f"texture image {image!r} not found"]
    return str(image_path), []


def format_obj(mesh: Mesh, header: str | None = None) -> str:
    """OBJ text for ``mesh``: its own vertices, polygons, per-corner UVs/normals, groups, materials."""
    out = []
    if header:
        out.extend(f"# {line}" for line in header.splitlines())
        out.append("")
    if mesh.material_library:
        out.append(f"mtllib {mesh.material_library}")
    text = "\n".join(out) + ("\n" if out else "")
    if mesh.colors is not None:
        text += _format_rows("v", np.hstack([mesh.vertices, mesh.colors[:, :3]]))
    else:
        text += _format_rows("v", mesh.vertices)
    if mesh.uvs is not None:
        text += _format_rows("vt", mesh.uvs)
    if mesh.normals is not None:
        text += _format_rows("vn", mesh.normals)
    if mesh.is_points:
        if mesh.n_vertices:
            text += "p " + " ".join(str(i + 1) for i in range(mesh.n_vertices)) + "\n"
        return text

    fv = mesh.face_vertices + 1
    vt = mesh.face_uvs + 1 if mesh.face_uvs is not None else None
    vn = mesh.face_normals + 1 if mesh.face_normals is not None else None
    corner_text = fv.astype(str).astype(object)
    if vt is not None and vn is not None:
        corner_text = corner_text + "/" + np.where(vt > 0, vt.astype(str), "").astype(object) + "/" + np.where(vn > 0, vn.astype(str), "").astype(object)
    elif vt is not None:
        corner_text = corner_text + "/" + np.where(vt > 0, vt.astype(str), "").astype(object)
    elif vn is not None:
        corner_text = corner_text + "//" + np.where(vn > 0, vn.astype(str), "").astype(object)
    corner_text = np.array([c.rstrip("/") if c.endswith("/") else c for c in corner_text], dtype=object)

    lines = []
    last_group = last_material = -2
    offsets = mesh.face_offsets
    for i in range(mesh.n_faces):
        if mesh.face_groups is not None and mesh.face_groups[i] != last_group:
            last_group = mesh.face_groups[i]
            if last_group >= 0:
                lines.append(f"g {mesh.group_names[last_group]}")
        if mesh.face_materials is not None and mesh.face_materials[i] != last_material:
            last_material = mesh.face_materials[i]
            if last_material >= 0:
                lines.append(f"usemtl {mesh.material_names[last_material]}")
        lines.append("f " + " ".join(corner_text[offsets[i]:offsets[i + 1]]))
    return text + "\n".join(lines) + "\n"


def read_obj(data: bytes, path) -> tuple[Mesh, list[str]]:
    """Read OBJ file content (``path`` names it in errors and locates the material library)."""
    from dataclasses import replace

    from faceapp.errors import EmptyMeshError, FaceIndexError, MeshFormatError
    from faceapp.io.validation import check_finite, decode_text

    text, warnings = decode_text(path, data, "OBJ")
    try:
        mesh, parse_warnings = parse_obj(text)
    except ObjIndexError as error:
        raise FaceIndexError(path, str(error)) from None
    except ObjParseError as error:
        raise MeshFormatError(path, str(error)) from None
    except ValueError as error:  # attribute arrays the Mesh refuses
        raise MeshFormatError(path, str(error)) from None
    if mesh.n_vertices == 0:
        raise EmptyMeshError(path, "no vertices ('v' lines)")
    check_finite(path, mesh.vertices)
    texture, texture_warnings = resolve_texture(mesh, Path(path).parent)
    if texture:
        mesh = replace(mesh, texture_path=texture)
    return mesh, warnings + parse_warnings + texture_warnings


def write_obj(mesh: Mesh, path, fmt: str = "obj", header: str | None = None, **options) -> list[str]:
    """Write ``mesh`` as OBJ text to ``path`` (not atomic by itself: use ``save_mesh``)."""
    if options:
        raise TypeError(f"unknown OBJ option(s): {', '.join(options)}")
    Path(path).write_text(format_obj(mesh, header=header), encoding="utf-8")
    return []
