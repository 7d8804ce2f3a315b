"""Pipeline stage: load the target face and describe it (what the CLI demo and the GUI share)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from faceapp.core.mesh import Mesh


@dataclass(frozen=True, eq=False)
class Target:
    """A loaded target: the mesh (or point cloud) in its own units and vertex order."""

    path: Path
    mesh: Mesh
    warnings: tuple[str, ...] = field(default=())


def load_target(path) -> Target:
    """Read a target mesh or point cloud; bad input raises a :class:`faceapp.errors.FaceappError`."""
    path = Path(path)
    try:
        from faceapp.io.meshes import load_mesh
    except ImportError:  # until faceapp.io.meshes lands: OBJ only
        mesh, warnings = _load_obj(path)
        return Target(path=path, mesh=mesh, warnings=tuple(warnings))
    loaded = load_mesh(path)
    return Target(path=path, mesh=loaded.mesh, warnings=tuple(loaded.warnings))


def _load_obj(path: Path):
    from faceapp.errors import EmptyMeshError, MeshFileError, MeshFormatError, UnknownFormatError
    from faceapp.io.obj import ObjParseError, parse_obj

    if path.suffix.lower() != ".obj":
        raise UnknownFormatError(path, f"unknown mesh format {path.suffix or '(no extension)'!r}")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise MeshFormatError(path, "not a text OBJ file (bad UTF-8)") from None
    except OSError as error:
        raise MeshFileError(path, error.strerror or str(error)) from None
    try:
        mesh, warnings = parse_obj(text)
    except ObjParseError as error:
        raise MeshFormatError(path, str(error)) from None
    if mesh.n_vertices == 0:
        raise EmptyMeshError(path, "no vertices")
    return mesh, warnings


def target_summary(target: Target) -> dict:
    """A JSON-ready description of the target: file, kind, counts, parts, holes, bounding box."""
    mesh = target.mesh
    bounds = mesh.bounds
    return {
        "file": target.path.name,
        "kind": mesh.kind,
        "vertices": mesh.n_vertices,
        "faces": mesh.n_faces,
        "triangles": int(len(mesh.triangles)),
        "parts": mesh.n_components,
        "holes": mesh.n_holes,
        "bounds": {"min": [float(v) for v in bounds[0]], "max": [float(v) for v in bounds[1]]},
        "diagonal": mesh.diagonal,
        "warnings": list(target.warnings),
    }
