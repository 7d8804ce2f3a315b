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

Two readers give the same result: :func:`_parse_regular_obj` reads the common layout
(one statement kind per line, one corner format, positive indices, no repeated corner)
a statement kind at a time with numpy, and hands anything else to the careful line-by-line
:func:`_parse_obj_by_line`, which also gives every error and warning with its line number.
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


def parse_obj(text: str) -> tuple[Mesh, list[str]]:
    """Parse OBJ text into a :class:`Mesh` and a list of warnings.

    Raises :class:`ObjParseError` with the line number for malformed statements.
    """
    parsed = _parse_regular_obj(text)
    return parsed if parsed is not None else _parse_obj_by_line(text)


# ---------------------------------------------------------------- shared by both readers

def _statement_tokens(line: str) -> list[str]:
    """The words of one logical line, without its ``#`` comment."""
    hash_at = line.find("#")
    return (line[:hash_at] if hash_at >= 0 else line).split()


class _Names:
    """Groups, materials and material library, as the statements of a file set them in order."""

    def __init__(self):
        self.groups: dict[str, int] = {}
        self.materials: dict[str, int] = {}
        self.group = -1
        self.material = -1
        self.library: str | None = None

    def read(self, head: str, rest: list[str]) -> bool:
        """Apply a ``g``/``o``/``usemtl``/``mtllib`` statement; False for any other statement."""
        if head in ("g", "o"):
            self.group = self.groups.setdefault(" ".join(rest) if rest else "default", len(self.groups))
        elif head == "usemtl":
            self.material = self.materials.setdefault(" ".join(rest) if rest else "default", len(self.materials))
        elif head == "mtllib":
            self.library = " ".join(rest) if rest else None
        else:
            return False
        return True


def _vertex_colors(colors) -> np.ndarray:
    """(n, 3) float colours in [0, 1] of (n, 3) file colours, read as 0-255 when any exceeds 1."""
    colors = np.array(colors, dtype=np.float64)
    if colors.max(initial=0.0) > 1.0:
        colors = colors / 255.0
    return np.clip(colors, 0.0, 1.0)


def _obj_mesh(names: _Names, vertices, colors, uvs, normals, face_vertices, face_offsets,
              face_uvs, face_normals, face_groups, face_materials) -> Mesh:
    """The Mesh of parsed OBJ parts; ``uvs``/``normals`` are kept only with their corner indices."""
    n_faces = len(face_offsets) - 1
    return Mesh(
        vertices=np.array(vertices, dtype=np.float64).reshape(-1, 3),
        face_vertices=np.array(face_vertices, dtype=np.int64),
        face_offsets=np.array(face_offsets, dtype=np.int64),
        uvs=np.array(uvs, dtype=np.float64).reshape(-1, 2) if face_uvs is not None else None,
        face_uvs=np.array(face_uvs, dtype=np.int64) if face_uvs is not None else None,
        normals=np.array(normals, dtype=np.float64).reshape(-1, 3) if face_normals is not None else None,
        face_normals=np.array(face_normals, dtype=np.int64) if face_normals is not None else None,
        colors=colors,
        face_groups=np.array(face_groups, dtype=np.int64) if names.groups and n_faces else None,
        group_names=tuple(names.groups),
        face_materials=np.array(face_materials, dtype=np.int64) if names.materials and n_faces else None,
        material_names=tuple(names.materials),
        material_library=names.library,
    )


# ---------------------------------------------------------------- the careful reader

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


def _parse_obj_by_line(text: str) -> tuple[Mesh, list[str]]:
    """:func:`parse_obj` one statement at a time: any OBJ text, errors and warnings with line numbers."""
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
    names = _Names()
    point_elements: list[int] = []
    dropped = 0
    unknown: dict[str, int] = {}
    has_vt = has_vn = False

    for line_number, raw in _logical_lines(text):
        tokens = _statement_tokens(raw)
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
            face_group.append(names.group)
            face_material.append(names.material)
        elif head == "p":
            point_elements.extend(_resolve(t, len(positions), line_number, "vertex") for t in rest)
        elif names.read(head, rest) or head in OBJ_IGNORED:
            continue
        else:
            unknown[head[:20]] = unknown.get(head[:20], 0) + 1

    warnings = []
    if unknown:
        listed = ", ".join(f"{name!r} x{count}" for name, count in list(unknown.items())[:5])
        warnings.append(f"ignored {sum(unknown.values())} unknown statement(s): {listed}")
    if dropped:
        warnings.append(f"dropped {dropped} degenerate face(s) with fewer than 3 distinct vertices")
    vertex_colors = None
    if colors and len(colors) == len(positions):
        vertex_colors = _vertex_colors(colors)
    elif colors:
        warnings.append("ignored vertex colours given on only some vertices")
    mesh = _obj_mesh(names, positions, vertex_colors, uvs, normals, corner_v, offsets,
                     corner_vt if has_vt else None, corner_vn if has_vn else None, face_group, face_material)
    if point_elements and mesh.n_faces:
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


# ---------------------------------------------------------------- the fast reader of the common layout

# line kinds, from a line's first three bytes
_BLANK, _COMMENT, _OTHER, _V, _VT, _VN, _F = range(7)
_NEWLINE, _SPACE, _HASH, _SLASH, _BACKSLASH = 10, 32, 35, 47, 92
# ASCII line breaks of str.splitlines() become "\n" and spaces of str.split() " " (CRLF first
# becomes "\n"); non-ASCII ones send the text to the careful reader
_ASCII_BREAKS_AND_SPACES = b"\r\x0b\x0c\x1c\x1d\x1e\t\x1f"
_TO_NEWLINE_AND_SPACE = bytes.maketrans(_ASCII_BREAKS_AND_SPACES, b"\n\n\n\n\n\n  ")
_UNICODE_SPACES = "\x85\xa0\u1680" + "".join(map(chr, range(0x2000, 0x200B))) + "\u2028\u2029\u202f\u205f\u3000"
_MAX_INDEX_DIGITS = 18  # every index of up to 18 digits fits in int64
_FACE_TO_NUMBERS = bytes.maketrans(b"f/", b"  ")


def _parse_regular_obj(text: str) -> tuple[Mesh, list[str]] | None:
    """:func:`parse_obj` of a file in the common layout, a statement kind at a time; None otherwise.

    The common layout: ``v`` lines with 3 or 6 numbers, ``vt`` with 2 or 3, ``vn`` with 3,
    ``f`` lines of any arity whose corners all have one format (``a``, ``a/b``, ``a//c``,
    ``a/b/c``) with positive indices to elements defined before the face and no repeated
    vertex, ``#`` comment lines, blank lines, ``g``/``o``/``usemtl``/``mtllib`` and ignored
    statements. For anything else (continuations, trailing comments, negative indices,
    ``p``, unknown statements, ...) it returns None, and the careful reader gives the result,
    its warnings or its error.
    """
    data = _normalized_bytes(text)
    if data is None:
        return None
    buf = np.frombuffer(data, dtype=np.uint8)
    ends = np.flatnonzero(buf == _NEWLINE)
    if np.any(buf[np.maximum(ends - 1, 0)] == _BACKSLASH):  # a line continuation
        return None
    starts = np.concatenate([[0], ends[:-1] + 1])
    kind = _line_kinds(buf, starts)

    names = _Names()
    other = np.flatnonzero(kind == _OTHER)
    group_after, material_after = np.full(len(other), -1, np.int64), np.full(len(other), -1, np.int64)
    for i, (start, end) in enumerate(zip(starts[other].tolist(), ends[other].tolist())):
        tokens = _statement_tokens(data[start:end].decode("utf-8"))
        if tokens and not (names.read(tokens[0], tokens[1:]) or tokens[0] in OBJ_IGNORED):
            return None  # v/vt/vn/f/p written irregularly, or an unknown statement
        group_after[i], material_after[i] = names.group, names.material

    rows, lines = {}, {}
    for which, widths in ((_V, (3, 6)), (_VT, (2, 3)), (_VN, (3,))):
        block, lines[which] = _lines_of_kind(data, starts, ends, kind, which)
        rows[which] = _number_rows(block, len(lines[which]), widths)
        if rows[which] is None:
            return None
    block, face_lines = _lines_of_kind(data, starts, ends, kind, _F)
    corners = _face_corners(block, len(face_lines))
    if corners is None:
        return None
    fields, offsets, has_vt, has_vn = corners

    # every index refers to an element defined before its face, and no face repeats a vertex
    for index, which in zip(fields.T, [_V] + [_VT] * has_vt + [_VN] * has_vn):
        defined = np.searchsorted(lines[which], face_lines)  # elements of that kind before each face
        if len(index) and (index.min() < 1 or np.any(np.maximum.reduceat(index, offsets[:-1]) > defined)):
            return None
    face_vertices = fields[:, 0] - 1
    if _has_repeated_corner(face_vertices, offsets):
        return None

    before = np.searchsorted(other, face_lines) - 1  # the last other statement before each face, -1: none
    face_groups, face_materials = np.append(group_after, -1)[before], np.append(material_after, -1)[before]
    positions = rows[_V]
    mesh = _obj_mesh(
        names, positions[:, :3], _vertex_colors(positions[:, 3:]) if positions.shape[1] == 6 else None,
        rows[_VT][:, :2], rows[_VN], face_vertices, offsets,
        fields[:, 1] - 1 if has_vt else None, fields[:, -1] - 1 if has_vn else None, face_groups, face_materials)
    return mesh, []


def _normalized_bytes(text: str) -> bytes | None:
    """UTF-8 of ``text`` with its lines ending in ``\\n`` and spaces as `` ``; None if it has non-ASCII ones."""
    if text.isascii():
        data = text.encode("ascii")
    elif any(char in text for char in _UNICODE_SPACES):
        return None
    else:
        try:
            data = text.encode("utf-8")
        except UnicodeEncodeError:  # lone surrogates
            return None
    if any(byte in data for byte in _ASCII_BREAKS_AND_SPACES):
        data = data.replace(b"\r\n", b"\n").translate(_TO_NEWLINE_AND_SPACE)
    return data if data.endswith(b"\n") else data + b"\n"


def _line_kinds(buf: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(lines,) int8 kind of every line (``_V``, ``_F``, ...) from its first three bytes."""
    b0, b1, b2 = (np.take(buf, starts + k, mode="clip") for k in range(3))
    kind = np.full(len(starts), _OTHER, dtype=np.int8)
    kind[b0 == _NEWLINE] = _BLANK
    kind[b0 == _HASH] = _COMMENT
    vertex = b0 == ord("v")
    kind[vertex & (b1 == _SPACE)] = _V
    kind[vertex & (b1 == ord("t")) & (b2 == _SPACE)] = _VT
    kind[vertex & (b1 == ord("n")) & (b2 == _SPACE)] = _VN
    kind[(b0 == ord("f")) & (b1 == _SPACE)] = _F
    return kind


def _lines_of_kind(data: bytes, starts: np.ndarray, ends: np.ndarray, kind: np.ndarray,
                   which: int) -> tuple[bytes, np.ndarray]:
    """(every line of one kind, each ending with ``\\n``, joined; (m,) int their line indices)."""
    lines = np.flatnonzero(kind == which)
    if not len(lines):
        return b"", lines
    breaks = np.flatnonzero(np.diff(lines) != 1) + 1  # one slice of ``data`` per run of such lines
    first, last = lines[np.concatenate([[0], breaks])], lines[np.concatenate([breaks - 1, [len(lines) - 1]])]
    return b"".join(data[s:e] for s, e in zip(starts[first].tolist(), (ends[last] + 1).tolist())), lines


def _number_rows(block: bytes, n_lines: int, widths: tuple[int, ...]) -> np.ndarray | None:
    """(n_lines, w) float numbers after each line's keyword, if every line has w of them, w in ``widths``.

    The keyword is no number, so when all the other words are and there are (w + 1) per
    line, the keywords are exactly every (w + 1)-th word.
    """
    if n_lines == 0:
        return np.zeros((0, widths[0]))
    words = block.split()
    per_line = len(words) // n_lines
    if len(words) != per_line * n_lines or per_line - 1 not in widths:
        return None
    del words[::per_line]
    try:
        values = np.fromiter(map(float, words), dtype=np.float64, count=len(words))
    except ValueError:
        return None
    return values.reshape(n_lines, per_line - 1)


def _face_corners(block: bytes, n_faces: int) -> tuple[np.ndarray, np.ndarray, bool, bool] | None:
    """((k, fields) int 1-based indices, (f + 1,) offsets, has uvs, has normals) of ``f`` lines, or None.

    Every corner must have the format of the first one (``a``, ``a/b``, ``a//c`` or ``a/b/c``),
    with indices of digits only; words may be separated by any run of spaces.
    """
    if n_faces == 0:
        return np.zeros((0, 1), np.int64), np.zeros(1, np.int64), False, False
    buf = np.frombuffer(block, dtype=np.uint8)
    at = np.flatnonzero((buf - ord("0")) >= 10)  # every byte but digits
    char = buf[at]
    digits = np.diff(at, prepend=-1) - 1  # length of the digit run that ends at each of them
    # a run of spaces (with the line's end) separates two words: keep its first byte, as "\n" if the run ends the line
    space = (char == _SPACE) | (char == _NEWLINE)
    repeated = np.concatenate([[False], space[1:] & space[:-1] & (digits[1:] == 0)])
    if repeated.any():
        run_start = np.maximum.accumulate(np.where(repeated, 0, np.arange(len(char))))
        char[run_start[repeated & (char == _NEWLINE)]] = _NEWLINE
        char, digits = char[~repeated], digits[~repeated]
    # every line starts with "f " (its kind), so the only "f" bytes are the line heads when there are n_faces
    head = char == ord("f")
    if np.count_nonzero(head) != n_faces:
        return None
    keep = ~(head | np.concatenate([[False], head[:-1]]))
    char, digits = char[keep], digits[keep]
    # what remains ends every field of every corner: "/" inside a corner, " " or "\n" after it
    corner_end = (char == _SPACE) | (char == _NEWLINE)
    if not corner_end.any():
        return None
    width = int(np.argmax(corner_end)) + 1
    if width > 3 or len(char) % width:
        return None
    char, digits = char.reshape(-1, width), digits.reshape(-1, width)
    present = np.ones(width, dtype=bool)
    if width == 3 and digits[0, 1] == 0:
        present[1] = False  # a//c
    if (np.any(char[:, :-1] != _SLASH) or not np.all(corner_end.reshape(-1, width)[:, -1])
            or np.any((digits > 0) != present) or digits.max() > _MAX_INDEX_DIGITS):
        return None
    face_end = np.flatnonzero(char[:, -1] == _NEWLINE)
    offsets = np.concatenate([[0], face_end + 1])
    if len(face_end) != n_faces or np.any(np.diff(offsets) < 3):
        return None
    # only digit runs and separators are left: numpy reads the runs in order
    numbers = np.fromstring(block.translate(_FACE_TO_NUMBERS), dtype=np.int64, sep=" ")
    if numbers.size != len(char) * int(present.sum()):
        return None
    return numbers.reshape(len(char), -1), offsets, bool(width >= 2 and present[1]), width == 3


def _has_repeated_corner(face_vertices: np.ndarray, offsets: np.ndarray) -> bool:
    """Whether any polygon lists a vertex twice (``face_vertices`` (k,) int, ``offsets`` (f + 1,) int)."""
    sizes = np.diff(offsets)
    uniform = len(sizes) > 0 and sizes.min() == sizes.max()
    for size in [int(sizes[0])] if uniform else np.unique(sizes).tolist():
        if uniform:
            rows = face_vertices.reshape(-1, size)
        else:
            rows = face_vertices[offsets[:-1][sizes == size][:, None] + np.arange(size)]
        if size > 8:  # sorted, a repeat is next to itself
            rows = np.sort(rows, axis=1)
            if np.any(rows[:, 1:] == rows[:, :-1]):
                return True
        elif any(np.any(rows[:, shift:] == rows[:, :-shift]) for shift in range(1, size)):
            return True
    return False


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
