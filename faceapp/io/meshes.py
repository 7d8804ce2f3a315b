"""Read and write meshes and point clouds in the formats faceapp supports.

:func:`load_mesh` picks the reader from the file's content where the format has a
signature (PLY, GLB, VTK, VTP, OFF, binary STL) and from its extension otherwise, runs the
checks every reader shares (:mod:`faceapp.io.validation`), and returns a
:class:`LoadedMesh` with the warnings. :func:`save_mesh` writes atomically.

Every reader keeps the file's vertex order and polygons. Bad input raises a
:class:`~faceapp.errors.MeshLoadError` subclass with a one-line reason, never another
exception: :class:`~faceapp.errors.MeshFileError` (missing, a folder, unreadable),
:class:`~faceapp.errors.UnknownFormatError`, :class:`~faceapp.errors.EmptyMeshError`,
:class:`~faceapp.errors.MeshFormatError` (and its :class:`~faceapp.errors.TruncatedMeshError`,
:class:`~faceapp.errors.FaceIndexError`), :class:`~faceapp.errors.NonFiniteCoordinatesError`,
:class:`~faceapp.errors.MeshTooLargeError` (estimated before anything big is allocated).
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path

from faceapp.core.mesh import Mesh
from faceapp.errors import (EmptyMeshError, MeshFileError, MeshFormatError, MeshLoadError,
                            MeshTooLargeError, MeshWriteError, UnknownFormatError)

#: format name -> file extensions (lower case)
FORMAT_EXTENSIONS: dict[str, tuple[str, ...]] = {
    "obj": (".obj",),
    "ply": (".ply",),
    "stl": (".stl",),
    "off": (".off",),
    "gltf": (".gltf",),
    "glb": (".glb",),
    "vtk": (".vtk",),
    "vtp": (".vtp",),
}

#: format name -> (module in faceapp.io, reader function, writer function or None)
_HANDLERS = {
    "obj": ("faceapp.io.obj", "read_obj", "write_obj"),
    "ply": ("faceapp.io.ply", "read_ply", "write_ply"),
    "stl": ("faceapp.io.stl", "read_stl", "write_stl"),
    "off": ("faceapp.io.off", "read_off", "write_off"),
    "gltf": ("faceapp.io.gltf", "read_gltf", "write_gltf"),
    "glb": ("faceapp.io.gltf", "read_gltf", "write_gltf"),
    "vtk": ("faceapp.io.vtk", "read_vtk", "write_vtk"),
    "vtp": ("faceapp.io.vtk", "read_vtp", "write_vtp"),
}

#: Memory a reader may need per byte of file, before its own header-based estimate:
#: text formats become Python lists, binary ones arrays of about the file's size.
_BYTES_PER_FILE_BYTE = {"obj": 12.0, "off": 8.0, "ply": 6.0, "stl": 6.0, "gltf": 4.0, "glb": 4.0,
                        "vtk": 6.0, "vtp": 8.0}

_SNIFF_BYTES = 4096


@dataclass(frozen=True, eq=False)
class LoadedMesh:
    """A mesh read from a file, with what the reader noticed.

    mesh     : the vertices and polygons in the file's own order
    path     : the file read
    format   : "obj", "ply", "stl", "off", "gltf", "glb", "vtk" or "vtp"
    warnings : one line each (dropped degenerate faces, unused vertices, merged STL corners...)
    """

    mesh: Mesh
    path: Path
    format: str
    warnings: tuple[str, ...] = ()


def mesh_formats() -> tuple[str, ...]:
    """Names of the formats :func:`load_mesh` reads."""
    return tuple(FORMAT_EXTENSIONS)


def format_from_extension(path) -> str | None:
    """The format named by the file's extension, or None."""
    suffix = Path(path).suffix.lower()
    for name, extensions in FORMAT_EXTENSIONS.items():
        if suffix in extensions:
            return name
    return None


def sniff_format(head: bytes, size: int) -> str | None:
    """The format recognised from the first bytes of a file (and its size), or None."""
    stripped = head.lstrip(b"\xef\xbb\xbf").lstrip()
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r"):
        return "ply"
    if head.startswith(b"glTF"):
        return "glb"
    if head.startswith(b"# vtk DataFile"):
        return "vtk"
    if stripped.startswith(b"<?xml") or stripped.startswith(b"<VTKFile"):
        return "vtp" if b"<VTKFile" in head and b"PolyData" in head else None
    first = stripped.split(b"\n", 1)[0].strip()
    word = first.split(b" ", 1)[0] if first else b""
    if word in (b"OFF", b"COFF", b"NOFF", b"CNOFF", b"STOFF", b"STCOFF", b"STNOFF", b"STCNOFF",
                b"4OFF", b"nOFF", b"CnOFF", b"NnOFF") or word.endswith(b"OFF") and len(word) <= 8:
        return "off"
    if size >= 84:
        count = int.from_bytes(head[80:84], "little") if len(head) >= 84 else -1
        if count >= 0 and 84 + 50 * count == size:
            return "stl"
    if stripped.startswith(b"solid") and b"facet" in head:
        return "stl"
    if stripped.startswith(b"{") and b'"asset"' in head:
        return "gltf"
    return None


def detect_format(path, head: bytes, size: int) -> tuple[str, list[str]]:
    """The format to read ``path`` as (content signature first, then extension) and warnings."""
    by_extension = format_from_extension(path)
    by_content = sniff_format(head, size)
    if by_content:
        if by_extension and by_extension != by_content and {by_content, by_extension} != {"gltf", "glb"}:
            return by_content, [f"the file is {by_content.upper()} despite its {Path(path).suffix} extension"]
        return by_content, []
    if by_extension:
        return by_extension, []
    raise UnknownFormatError(path, f"unknown mesh format {Path(path).suffix or '(no extension)'!r}; "
                                   f"faceapp reads {', '.join(ext for exts in FORMAT_EXTENSIONS.values() for ext in exts)}")


def _open_checked(path: Path) -> int:
    """The file size after checking the path is a readable file."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise MeshFileError(path, "no such file") from None
    except OSError as error:
        raise MeshFileError(path, f"cannot open: {error.strerror or error}") from None
    if path.is_dir():
        raise MeshFileError(path, "is a folder, not a mesh file")
    if not path.is_file():
        raise MeshFileError(path, "is not a regular file")
    if not os.access(path, os.R_OK):
        raise MeshFileError(path, "permission denied")
    return info.st_size


def _reader(fmt: str, writer: bool = False):
    module_name, read_name, write_name = _HANDLERS[fmt]
    module = importlib.import_module(module_name)
    return getattr(module, write_name if writer else read_name)


def load_mesh(path) -> LoadedMesh:
    """Read a mesh or point cloud from ``path`` (OBJ, PLY, STL, OFF, glTF/GLB, VTK, VTP).

    Raises a MeshLoadError subclass with a one-line reason for every kind of bad input.
    """
    from faceapp.io.memory import check_memory
    from faceapp.io.validation import clean_mesh

    path = Path(path)
    size = _open_checked(path)
    if size == 0:
        raise EmptyMeshError(path, "the file is empty")
    try:
        with open(path, "rb") as stream:
            head = stream.read(_SNIFF_BYTES)
    except OSError as error:
        raise MeshFileError(path, f"cannot read: {error.strerror or error}") from None
    fmt, warnings = detect_format(path, head, size)
    check_memory(path, size * (1.0 + _BYTES_PER_FILE_BYTE[fmt]), f"reading this {size}-byte {fmt.upper()} file")
    try:
        data = path.read_bytes()
    except MemoryError:
        raise MeshTooLargeError(path, "out of memory while reading the file") from None
    except OSError as error:
        raise MeshFileError(path, f"cannot read: {error.strerror or error}") from None
    try:
        mesh, reader_warnings = _reader(fmt)(data, path)
        mesh, clean_warnings = clean_mesh(mesh, path)
    except MeshLoadError:
        raise
    except MemoryError:
        raise MeshTooLargeError(path, "out of memory while reading the file") from None
    except RecursionError:
        raise MeshFormatError(path, "structure nested too deeply") from None
    return LoadedMesh(mesh=mesh, path=path, format=fmt,
                      warnings=tuple(warnings) + tuple(reader_warnings) + tuple(clean_warnings))


def save_mesh(mesh: Mesh, path, format: str | None = None, **options) -> tuple[str, ...]:
    """Write ``mesh`` to ``path`` atomically; returns warnings about what the format cannot hold.

    format  : one of :func:`mesh_formats` (default: from the extension)
    options : format specific, e.g. ``binary=False`` for ASCII PLY/STL/VTK
    Raises MeshWriteError for an unknown format or an unwritable destination.
    """
    from faceapp.io.atomic import atomic_output

    path = Path(path)
    fmt = (format or format_from_extension(path) or "").lower()
    if fmt not in _HANDLERS:
        raise MeshWriteError(f"{path}: cannot tell the format to write ({path.suffix or 'no extension'}); "
                             f"use one of {', '.join(FORMAT_EXTENSIONS)}")
    writer = _reader(fmt, writer=True)
    if not path.parent.is_dir():
        raise MeshWriteError(f"{path}: the folder {path.parent} does not exist")
    try:
        with atomic_output(path) as temp:
            warnings = writer(mesh, temp, fmt=fmt, **options)
    except OSError as error:
        raise MeshWriteError(f"{path}: cannot write: {error.strerror or error}") from None
    return tuple(warnings or ())
