"""The vectorised OBJ reader of the common layout (``faceapp.io.obj._parse_regular_obj``).

It must give exactly what the careful line-by-line reader gives (every Mesh field, bit for
bit, with the same dtypes, and the same warnings) or None, and ``parse_obj`` must then give
the careful reader's result or error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import faceapp
from faceapp.core.mesh import Mesh
from faceapp.io.obj import _parse_obj_by_line, _parse_regular_obj, format_obj, parse_obj
from faceapp.io.validation import decode_text


def assert_same_parse(got, expected):
    """Two (Mesh, warnings) results are identical: arrays byte for byte with the same dtype and shape."""
    (got_mesh, got_warnings), (expected_mesh, expected_warnings) = got, expected
    for field in dataclasses.fields(Mesh):
        a, b = getattr(got_mesh, field.name), getattr(expected_mesh, field.name)
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), f"{field.name}: {a!r} vs {b!r}"
            assert (a.dtype, a.shape) == (b.dtype, b.shape), field.name
            assert a.tobytes() == b.tobytes(), field.name  # exact, -0.0 and NaN included
        else:
            assert a == b, field.name
    assert got_warnings == expected_warnings


def assert_fast_path_taken(text: str):
    fast = _parse_regular_obj(text)
    assert fast is not None, "the fast path handed a regular file to the careful reader"
    assert_same_parse(fast, _parse_obj_by_line(text))
    assert_same_parse(parse_obj(text), fast)
    return fast[0]


def careful_outcome(text: str):
    try:
        return _parse_obj_by_line(text), None
    except ValueError as error:
        return None, error


def assert_handed_over(text: str):
    """The fast path declines, and parse_obj gives the careful reader's result or error."""
    assert _parse_regular_obj(text) is None
    expected, error = careful_outcome(text)
    if error is not None:
        with pytest.raises(type(error)) as raised:
            parse_obj(text)
        assert str(raised.value) == str(error)
    else:
        assert_same_parse(parse_obj(text), expected)
    return expected, error


# ---------------------------------------------------------------- the project's own files

def test_every_shipped_obj_takes_the_fast_path_with_the_careful_result(shared_data):
    files = sorted((shared_data / "targets").glob("*/*.obj")) + sorted(faceapp.resources_dir().rglob("*.obj"))
    files.append(shared_data / "ict-facekit" / "FaceXModel" / "generic_neutral_mesh.obj")
    assert len(files) >= 12
    for path in files:
        text, _ = decode_text(path, path.read_bytes())
        fast = _parse_regular_obj(text)
        assert fast is not None, f"{path.name}: fast path not taken"
        assert fast[0].n_faces > 0
        assert_same_parse(fast, _parse_obj_by_line(text))


# ---------------------------------------------------------------- generated files in the common layout

def grid_text(columns=4, rows=3, corner="a", arity="quads", colors=None, newline="\n") -> str:
    """A small (columns x rows) vertex grid OBJ with every corner format and polygon mix."""
    lines = []
    rng = np.random.default_rng(columns * rows)
    for j in range(rows):
        for i in range(columns):
            xyz = f"{i * 0.25 - 0.4} {j * 1.5e-1 + 2} {rng.normal():.9g}"
            if colors == "unit":
                xyz += f" {i / columns:.3f} {j / rows:.3f} 0.5"
            elif colors == "bytes":
                xyz += f" {i * 40} {j * 60} 255"
            lines.append(f"v {xyz}")
    lines += [f"vt {i / columns} {j / rows}" for j in range(rows) for i in range(columns)]
    lines += ["vn 0 0 1", "vn 0 1 0", "vn 1 0 0"]
    cells = [(i, j) for j in range(rows - 1) for i in range(columns - 1)]
    polygons = []
    for n, (i, j) in enumerate(cells):
        a, b, c, d = j * columns + i, j * columns + i + 1, (j + 1) * columns + i + 1, (j + 1) * columns + i
        if arity == "quads" or (arity == "mixed" and n % 3 == 0):
            polygons.append([a, b, c, d])
        else:
            polygons += [[a, b, c], [a, c, d]]
    if arity == "mixed":  # a pentagon and a heptagon over the last row
        polygons.append([0, 1, 2, columns + 2, columns + 1])
        polygons.append([k for k in range(columns)] + [2 * columns - 1, columns + 1, columns])
    for n, polygon in enumerate(polygons):
        words = []
        for k in polygon:
            vt, vn = k + 1, (k + n) % 3 + 1
            words.append({"a": f"{k + 1}", "a/b": f"{k + 1}/{vt}", "a//c": f"{k + 1}//{vn}",
                          "a/b/c": f"{k + 1}/{vt}/{vn}"}[corner])
        lines.append("f " + " ".join(words))
    return newline.join(lines) + newline


@pytest.mark.parametrize("corner", ["a", "a/b", "a//c", "a/b/c"])
@pytest.mark.parametrize("arity", ["triangles", "quads", "mixed"])
def test_every_corner_format_and_arity(corner, arity):
    mesh = assert_fast_path_taken(grid_text(corner=corner, arity=arity))
    assert (mesh.face_uvs is not None) == ("/" in corner and "//" not in corner)
    assert (mesh.face_normals is not None) == (corner.count("/") == 2)
    if arity == "mixed":
        assert set(mesh.face_sizes.tolist()) == {3, 4, 5, 7}


@pytest.mark.parametrize("colors", ["unit", "bytes"])
def test_vertex_colours_in_0_1_and_0_255(colors):
    mesh = assert_fast_path_taken(grid_text(colors=colors))
    assert mesh.colors is not None and mesh.colors.max() <= 1.0


def test_groups_objects_and_materials_switching_mid_file():
    text = """# exported by hand
mtllib  skin.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
o head
f 1 2 3
g left cheek
usemtl skin
f 1 3 4
s 1
g right cheek  # a comment after a name is dropped
f 1 4 5
usemtl
f 2 3 5
g
usemtl eyes
g head
f 3 4 5
s off
l 1 2
usemtl skin
f 1 2 5
g unused
"""
    mesh = assert_fast_path_taken(text)
    assert mesh.group_names == ("head", "left cheek", "right cheek", "default", "unused")
    assert mesh.face_groups.tolist() == [0, 1, 2, 2, 0, 0]
    assert mesh.material_names == ("skin", "default", "eyes")
    assert mesh.face_materials.tolist() == [-1, 0, 0, 1, 2, 0]
    assert mesh.material_library == "skin.mtl"


def test_comments_blank_lines_and_spacing():
    text = ("####\n#\n# Vertices: 4\n\n   \n  # indented comment\nv  0 0 0\nv\t1 0 0 \nv 1  1 0\nv 0 1 0\n"
            "vt 0 0 0\nvt 1 0 0\nvt 1 1 0\n\nf  1/1 2/2   3/3 \nf 1/1\t3/3 4/2\n# end\n")
    assert_fast_path_taken(text)


@pytest.mark.parametrize("newline", ["\r\n", "\r", "\x0c", "\x0b", "\x1c", "\x1d", "\x1e"])
def test_line_endings_of_splitlines(newline):
    assert_fast_path_taken(grid_text(corner="a/b/c", arity="mixed", newline=newline))


def test_odd_but_regular_numbers_read_like_python_floats():
    text = ("v -0 +1.5 .5\nv 5. 1e-3 1E+2\nv 1_000 -0.0 2.5e-310\nv nan inf -infinity\n"
            "v 0.1000000000000000055511151231257827 9007199254740993 1e23\nf 1 2 3\nf 01 002 4\n")
    mesh = assert_fast_path_taken(text)
    assert mesh.vertices[2, 0] == 1000.0 and np.signbit(mesh.vertices[0, 0])


def test_vertices_normals_interleaved_and_faces_between_vertices():
    text = "vn 0 0 1\nv 0 0 0\nvn 0 1 0\nv 1 0 0\nvn 1 0 0\nv 0 1 0\nf 1//1 2//2 3//3\nv 1 1 0\nf 2//3 4//1 3//2\n"
    assert_fast_path_taken(text)


def test_unicode_names_no_final_newline_tabs_and_unit_separator():
    text = "g Gesicht_ä\u00e9\nv 0 0 0\nv 1\x1f0 0\nv 0 1 0\nusemtl Haut—1\nf 1\t2 3"
    mesh = assert_fast_path_taken(text)
    assert mesh.group_names == ("Gesicht_äé",) and mesh.material_names == ("Haut—1",)


@pytest.mark.parametrize("text", ["", "# only a comment\n", "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
                                  "v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nvt 0 0\nvn 0 0 1\ns 1\n"])
def test_point_clouds_and_empty_files(text):
    mesh = assert_fast_path_taken(text)
    assert mesh.n_faces == 0


def test_format_obj_round_trip_of_a_random_mesh():
    rng = np.random.default_rng(7)
    vertices = rng.normal(size=(60, 3)) * 250.0
    polygons = [rng.permutation(60)[:k].tolist() for k in rng.integers(3, 7, size=40)]
    sizes = [len(p) for p in polygons]
    mesh = Mesh.from_polygons(
        vertices, polygons, uvs=rng.random((30, 2)), face_uvs=rng.integers(0, 30, sum(sizes)),
        normals=rng.normal(size=(10, 3)), face_normals=rng.integers(0, 10, sum(sizes)),
        colors=rng.random((60, 3)), face_groups=rng.integers(0, 3, 40), group_names=("a", "b", "c d"),
        face_materials=rng.integers(0, 2, 40), material_names=("m0", "m1"), material_library="x.mtl")
    read = assert_fast_path_taken(format_obj(mesh, header="a header\nof two lines"))
    assert np.array_equal(read.vertices, vertices) and np.array_equal(read.face_vertices, mesh.face_vertices)


def test_every_separator_of_the_careful_reader():
    """Characters str.split or str.splitlines separate at: ASCII ones are read fast, others handed over."""
    separators = [c for c in map(chr, range(0x110000)) if c.isspace() or len(f"a{c}b".splitlines()) > 1]
    assert len(separators) > 20
    for char in separators:
        if len(f"a{char}b".splitlines()) > 1:
            text = f"# a comment{char}v 0 0 0{char}v 1 0 0{char}{char}g a b{char}v 0 1 0{char}f 1 2 3{char}"
        else:
            text = f"v 0{char}0 0\nv 1 0 0\ng a{char}b\nv 0 1 0\nf 1 2{char}3\n"
        if char.isascii():
            assert_fast_path_taken(text)
        else:
            assert_handed_over(text)


# ---------------------------------------------------------------- files the careful reader must read

BASE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
IRREGULAR = {
    "continuation": BASE + "f 1 2 \\\n 3\n",
    "continued comment": "# a comment \\\n" + BASE + "f 1 2 3\n",
    "continuation at the end": BASE + "f 1 2 3\\",
    "trailing comment on v": "v 0 0 0 # origin\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "trailing comment on f": BASE + "f 1 2 3 # first\n",
    "comment glued to a number": BASE + "f 1 2 3#\n",
    "negative indices": BASE + "f -3 -2 -1\n",
    "negative texture index": BASE + "vt 0 0\nf 1/-1 2/1 3/1\n",
    "index zero": BASE + "f 0 1 2\n",
    "index out of range": BASE + "f 1 2 5\n",
    "huge index": BASE + "f 1 2 99999999999999999999\n",
    "forward reference": "v 0 0 0\nv 1 0 0\nf 1 2 3\nv 1 1 0\n",
    "forward texture reference": BASE + "f 1/1 2/1 3/2\nvt 0 0\nvt 1 1\n",
    "degenerate face dropped": BASE + "f 1 2 3\nf 1 1 2\n",
    "repeated corner kept": BASE + "f 1 2 2 3\n",
    "point elements": BASE + "p 1 2 3 4\n",
    "points beside faces": BASE + "f 1 2 3\np 4\n",
    "unknown statement": BASE + "foo bar\nf 1 2 3\n",
    "leading whitespace": "  v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "colours on some vertices": "v 0 0 0 1 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "four numbers": BASE + "v 1 1 1 1\nf 1 2 3\n",
    "seven numbers": "v 0 0 0 1 1 1 9\nv 1 0 0 1 1 1 9\nv 1 1 0 1 1 1 9\nf 1 2 3\n",
    "two numbers": BASE + "v 1 2\nf 1 2 3\n",
    "one texture number": BASE + "vt 0.5\nf 1/1 2/1 3/1\n",
    "two normal numbers": BASE + "vn 0 1\nf 1//1 2//1 3//1\n",
    "bare keyword": BASE + "vt\nf 1 2 3\n",
    "mixed corner formats": BASE + "vt 0 0\nf 1/1 2/1 3\n",
    "mixed corner formats, same slash count": BASE + "vt 0 0\nvn 0 0 1\nf 1/1/1 2 3/1\n",
    "mixed corner formats, same number count": BASE + "vt 0 0\nvt 1 0\nvt 1 1\nf 1/1 2 3 4/1\n",
    "mixed corner formats, same field count": BASE + "vt 0 0\nvn 0 0 1\nf 1//1 2/1/ 3//1\n",
    "a second f in a face": BASE + "f 1 2 3 f 4\n",
    "empty texture field": BASE + "vt 0 0\nf 1/ 2/ 3/\n",
    "empty normal field": BASE + "vt 0 0\nf 1/1/ 2/1/ 3/1/\n",
    "four fields": BASE + "f 1/1/1/1 2/1/1/1 3/1/1/1\n",
    "two corners": BASE + "f 1 2\n",
    "empty face": BASE + "f \n",
    "bad number": "v 0 0 x\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "hex number": "v 0x10 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "decimal comma": "v 0,5 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "fractional index": BASE + "f 1.0 2 3\n",
    "letters in an index": BASE + "f 1 2 3a\n",
    "non-breaking space": "v 0\xa00 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "line separator": "v 0 0 0\u2028v 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "arabic digits": "v \u0661 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n",
    "lone surrogate": "# \ud800\n" + BASE + "f 1 2 3\n",
}


@pytest.mark.parametrize("name", list(IRREGULAR))
def test_irregular_files_go_to_the_careful_reader(name):
    assert_handed_over(IRREGULAR[name])


def test_handed_over_files_keep_their_warnings_and_line_numbers():
    (mesh, warnings), _ = assert_handed_over(IRREGULAR["degenerate face dropped"])
    assert warnings == ["dropped 1 degenerate face(s) with fewer than 3 distinct vertices"] and mesh.n_faces == 1
    _, error = assert_handed_over(IRREGULAR["forward reference"])
    assert str(error) == "line 3: vertex index 3 out of range (only 2 defined so far)"
    _, error = assert_handed_over("v 0 0 0\n# two\n\nv 1 0 x\n")
    assert str(error).startswith("line 4: not a number")
    (mesh, warnings), _ = assert_handed_over(IRREGULAR["unknown statement"])
    assert warnings == ["ignored 1 unknown statement(s): 'foo' x1"] and mesh.n_faces == 1


# ---------------------------------------------------------------- random statements

WORDS = st.sampled_from(["0", "1", "2", "3", "4", "-1", "-2", "0.5", "1e3", "-0", "x", "#", "1/1", "2//1",
                         "3/1/1", "1/2", "/", "", "nan", "1_0", "05"])
JOINS = st.sampled_from([" ", " ", " ", "  ", "\t", " \x1f"])
HEADS = st.sampled_from(["v", "v", "v", "vt", "vn", "f", "f", "f", "g", "o", "usemtl", "mtllib", "s", "#", "p",
                         "", " v", "foo", "l"])


@st.composite
def obj_texts(draw) -> str:
    """Mostly regular OBJ text: a few vertices first, then random statements of random words."""
    newline = draw(st.sampled_from(["\n", "\n", "\r\n", "\r"]))
    vertices = draw(st.lists(st.tuples(*[st.integers(-3, 3)] * 3), min_size=3, max_size=6))
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    for _ in range(draw(st.integers(0, 12))):
        head = draw(HEADS)
        if head == "f" and draw(st.booleans()):  # a regular face
            corners = draw(st.permutations(range(1, len(vertices) + 1)))[:draw(st.integers(3, 5))]
            words = [str(k) for k in corners]
        else:
            words = draw(st.lists(WORDS, max_size=7))
        join = draw(JOINS)
        lines.append(join.join([head] + words) + draw(st.sampled_from(["", "", " ", " # c", "\\"])))
    return newline.join(lines) + draw(st.sampled_from([newline, ""]))


@settings(max_examples=400, deadline=None)
@given(obj_texts())
def test_random_statements_fast_result_is_the_careful_result(text):
    fast = _parse_regular_obj(text)
    expected, error = careful_outcome(text)
    if fast is not None:
        assert error is None, f"fast path read a file the careful reader rejects: {error}"
        assert_same_parse(fast, expected)
    elif error is not None:
        with pytest.raises(type(error), match="^line "):
            parse_obj(text)
    else:
        assert_same_parse(parse_obj(text), expected)
