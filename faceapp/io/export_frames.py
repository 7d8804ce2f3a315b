"""Per-frame mesh sequences: ``frame_0001.obj``, ``frame_0001.ply`` ... of the animated target.

Every frame is the target in its own topology and vertex order (vertex ``i`` of every file is
vertex ``i`` of the target), with its UVs, groups and materials, written with faceapp's own
OBJ and PLY writers (:func:`faceapp.io.obj.format_obj`, :func:`faceapp.io.ply.format_ply`):
each formats the mesh once, and every frame only rewrites the vertex positions in that output.
The file's own normals are dropped: they belong to the neutral shape and would be wrong on a
deformed frame (consumers recompute them). A ``manifest.json`` lists the files, the frame rate
and the frame times.

The whole sequence is written into a temporary folder beside the destination and moved in
when complete (:func:`faceapp.io.export_support.atomic_folder`): a failed or cancelled export
leaves the destination as it was.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import replace
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh
from faceapp.errors import ExportError
from faceapp.io.export_support import Cancel, Progress, atomic_folder, check_cancelled, report

FRAME_FORMATS = ("obj", "ply")
MANIFEST_NAME = "manifest.json"


def frame_file_name(index: int, fmt: str, count: int, prefix: str = "frame") -> str:
    """``frame_0001.obj`` for index 0 (numbers start at 1, at least 4 digits, enough for ``count``)."""
    digits = max(4, len(str(count)))
    return f"{prefix}_{index + 1:0{digits}d}.{fmt}"


class _ObjFrames:
    """OBJ text of many frames of one mesh: only the ``v`` lines change from frame to frame.

    :func:`faceapp.io.obj.format_obj` formats the whole mesh once; every frame then reuses
    its text before and after the vertex block (UVs, normals, groups, materials, faces) and
    formats just its positions, keeping any per-vertex colours: float64 positions the way
    ``format_obj`` does (``repr``), float32 ones (the evaluators' output) with 9 significant
    digits; both read back exactly. If the block cannot be found, every frame is formatted in full.
    """

    def __init__(self, mesh: Mesh):
        from faceapp.io.obj import format_obj

        self.mesh = mesh
        text = format_obj(mesh)
        lines = text.split("\n")
        starts = [i for i, line in enumerate(lines) if line.startswith("v ")]
        n = mesh.n_vertices
        self.simple = len(starts) == n and (n == 0 or starts[-1] - starts[0] == n - 1)
        if self.simple and n:
            first, last = starts[0], starts[-1]
            self.prefix = "\n".join(lines[:first]) + ("\n" if first else "")
            self.suffix = "\n" + "\n".join(lines[last + 1:])
            self.tails = [line.split(" ", 4)[4:] for line in lines[first:last + 1]]
            self.tails = [(" " + t[0]) if t else "" for t in self.tails]

    def text(self, positions: np.ndarray) -> str:
        if not self.simple or self.mesh.n_vertices == 0:
            from faceapp.io.obj import format_obj

            return format_obj(replace(self.mesh, vertices=positions))
        rows = positions.tolist()
        if positions.dtype == np.float32:
            # 9 significant digits read back as exactly the same float32 (what the evaluators make)
            body = "\n".join(["v %.9g %.9g %.9g%s" % (x, y, z, tail) for (x, y, z), tail in zip(rows, self.tails)])
        else:
            body = "\n".join([f"v {x!r} {y!r} {z!r}{tail}" for (x, y, z), tail in zip(rows, self.tails)])
        return self.prefix + body + self.suffix


class _PlyFrames:
    """Binary PLY bytes of many frames of one mesh: only the x/y/z of the vertex rows change.

    :func:`faceapp.io.ply.format_ply` writes a header, one fixed-size record per vertex
    starting with double x, y, z, then the faces. Its output for the neutral is kept and, per
    frame, the positions are written into a copy of the vertex block. The layout is checked
    once against a full ``format_ply`` of moved vertices; if it differs, every frame is
    formatted in full.
    """

    def __init__(self, mesh: Mesh):
        from faceapp.io.ply import format_ply

        self.mesh = mesh
        data = format_ply(mesh, binary=True)
        marker = b"end_header\n"
        n = mesh.n_vertices
        head = data.find(marker) + len(marker)
        record = 24 + (mesh.colors.shape[1] if mesh.colors is not None else 0)
        self.fast = head > len(marker) and n > 0 and len(data) >= head + n * record
        if self.fast:
            self.head, self.record = data[:head], record
            self.block = np.frombuffer(data, np.uint8, n * record, head).reshape(n, record).copy()
            self.tail = data[head + n * record:]
            probe = mesh.vertices * 1.5 + 0.25
            self.fast = self.bytes(probe) == format_ply(replace(mesh, vertices=probe), binary=True)

    def bytes(self, positions: np.ndarray) -> bytes:
        if not self.fast:
            from faceapp.io.ply import format_ply

            return format_ply(replace(self.mesh, vertices=positions), binary=True)
        block = self.block.copy()
        block[:, :24] = np.ascontiguousarray(positions, dtype="<f8").view(np.uint8).reshape(-1, 24)
        return self.head + block.tobytes() + self.tail


def _frame_bytes(positions: np.ndarray, fmt: str, writers: dict) -> bytes:
    if fmt == "obj":
        return writers["obj"].text(positions).encode("utf-8")
    return writers["ply"].bytes(positions)


def write_frames(folder, mesh: Mesh, frames: Iterable[np.ndarray], count: int | None = None,
                 formats: Iterable[str] = FRAME_FORMATS, *, fps: float | None = None,
                 metadata: Mapping | None = None, prefix: str = "frame",
                 progress: Progress | None = None, cancel: Cancel | None = None) -> list[Path]:
    """Write one mesh file per frame and format into ``folder`` (replaced as a whole).

    mesh    : the target (topology, UVs, groups, materials are kept)
    frames  : (f, N, 3) array or any iterable of (N, 3) positions (e.g. a generator evaluating
              frames lazily); ``count`` is its length when it has none
    formats : subset of ("obj", "ply")
    fps     : frame rate recorded in the manifest with the frame times
    returns : the written files (in the final folder), frame by frame
    """
    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in FRAME_FORMATS]
    if unknown or not formats:
        raise ExportError(f"frame formats must be among {', '.join(FRAME_FORMATS)}, got {', '.join(unknown) or 'none'}")
    if count is None:
        count = len(frames)  # type: ignore[arg-type]
    folder = Path(folder)
    base = replace(mesh, normals=None, face_normals=None, vertex_normals=None)
    names: list[list[str]] = []
    writers = {"obj": _ObjFrames(base) if "obj" in formats else None,
               "ply": _PlyFrames(base) if "ply" in formats else None}
    with atomic_folder(folder) as temp:
        for index, positions in enumerate(frames):
            check_cancelled(cancel)
            if index >= count:
                raise ExportError(f"more frames than the {count} announced")
            positions = np.asarray(positions)
            if positions.dtype != np.float32:
                positions = positions.astype(np.float64)
            if positions.shape != mesh.vertices.shape:
                raise ExportError(f"frame {index + 1} has shape {positions.shape}, the target {mesh.vertices.shape}")
            row = []
            for fmt in formats:
                name = frame_file_name(index, fmt, count, prefix)
                (temp / name).write_bytes(_frame_bytes(positions, fmt, writers))
                row.append(name)
            names.append(row)
            report(progress, index + 1, count, f"frame {index + 1}/{count}")
        if len(names) != count:
            raise ExportError(f"got {len(names)} frames, expected {count}")
        manifest = {"schema": "faceapp-frames", "version": 1, "frames": count, "formats": list(formats),
                    "files": names, "vertices": mesh.n_vertices, "polygons": mesh.n_faces}
        if fps is not None:
            manifest["fps"] = fps
            manifest["times"] = (np.arange(count) / fps).tolist()
        if metadata:
            manifest["metadata"] = dict(metadata)
        (temp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
        check_cancelled(cancel)
    return [folder / name for row in names for name in row]


def write_shapes(folder, mesh: Mesh, shape_names, deltas, formats: Iterable[str] = ("obj",), *,
                 progress: Progress | None = None, cancel: Cancel | None = None) -> list[Path]:
    """Write every shape at full weight (``neutral + delta_k``) as ``<shape name>.obj``/``.ply``.

    The target's own topology and vertex order, like the frames; ``folder`` is replaced as a
    whole, with a ``manifest.json`` naming the file of each shape.
    """
    from faceapp.io.export_support import safe_file_stem

    formats = tuple(dict.fromkeys(f.lower() for f in formats))
    unknown = [f for f in formats if f not in FRAME_FORMATS]
    if unknown or not formats:
        raise ExportError(f"shape formats must be among {', '.join(FRAME_FORMATS)}, got {', '.join(unknown) or 'none'}")
    shape_names = [str(s) for s in shape_names]
    deltas = np.asarray(deltas)
    if deltas.shape != (len(shape_names),) + mesh.vertices.shape:
        raise ExportError(f"shape deltas have shape {deltas.shape}, expected ({len(shape_names)}, {mesh.n_vertices}, 3)")
    stems = [safe_file_stem(name) for name in shape_names]
    if len(set(stems)) != len(stems):
        raise ExportError("two shape names map to the same file name")
    base = replace(mesh, normals=None, face_normals=None, vertex_normals=None)
    writers = {"obj": _ObjFrames(base) if "obj" in formats else None,
               "ply": _PlyFrames(base) if "ply" in formats else None}
    files: dict[str, list[str]] = {}
    folder = Path(folder)
    with atomic_folder(folder) as temp:
        for index, (name, stem) in enumerate(zip(shape_names, stems)):
            check_cancelled(cancel)
            positions = mesh.vertices + deltas[index]
            files[name] = []
            for fmt in formats:
                (temp / f"{stem}.{fmt}").write_bytes(_frame_bytes(positions, fmt, writers))
                files[name].append(f"{stem}.{fmt}")
            report(progress, index + 1, len(shape_names), f"shape {name}")
        manifest = {"schema": "faceapp-shapes", "version": 1, "shapes": files, "vertices": mesh.n_vertices}
        (temp / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return [folder / name for row in files.values() for name in row]
