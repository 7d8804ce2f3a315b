"""Pipeline stage: load the target face and describe it (what the CLI demo and the GUI share)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh


@dataclass(frozen=True, eq=False)
class Target:
    """A loaded target: the mesh (or point cloud) in its own units and vertex order.

    format   : the file format read ("obj", "ply", "stl", "off", "gltf", "glb", "vtk", "vtp")
    warnings : what the reader noticed, one line each
    """

    path: Path
    mesh: Mesh
    format: str | None = None
    warnings: tuple[str, ...] = field(default=())


def load_target(path) -> Target:
    """Read a target mesh or point cloud; bad input raises a :class:`faceapp.errors.FaceappError`."""
    from faceapp.io.meshes import load_mesh

    path = Path(path)
    loaded = load_mesh(path)
    return Target(path=path, mesh=loaded.mesh, format=loaded.format, warnings=tuple(loaded.warnings))


def target_summary(target: Target) -> dict:
    """A JSON-ready description of the target: file, kind, counts, parts, holes, bounding box.

    Parts and holes are those of the surface: vertices the file repeats at one position (a glTF's
    texture seams) are joined first and counted as ``repeated_vertices``; ``turned_triangles``
    counts the triangles wound against the rest of their surface (faceapp turns them for its
    own use, :attr:`Mesh.oriented_triangles`)."""
    mesh = target.mesh
    bounds = mesh.bounds
    surface = mesh.welded()[0]
    return {
        "file": target.path.name,
        "format": target.format,
        "kind": mesh.kind,
        "vertices": mesh.n_vertices,
        "faces": mesh.n_faces,
        "triangles": int(len(mesh.triangles)),
        "parts": surface.n_components,
        "holes": surface.n_holes,
        "repeated_vertices": mesh.n_vertices - surface.n_vertices,
        "turned_triangles": 0 if mesh.is_points else int(np.count_nonzero(
            np.any(surface.oriented_triangles != surface.triangles, axis=1))),
        "bounds": {"min": [float(v) for v in bounds[0]], "max": [float(v) for v in bounds[1]]},
        "diagonal": mesh.diagonal,
        "warnings": list(target.warnings),
    }


def target_orientation(target: Target):
    """The likely orientation of the target's face (:class:`faceapp.core.orientation.Orientation`),
    or None when it cannot be estimated (too few points, no clear symmetry plane).

    Takes a few seconds on a 50k-vertex mesh: the GUI runs it in a worker thread.
    """
    from faceapp.core.orientation import estimate_orientation

    mesh = target.mesh
    try:
        return estimate_orientation(mesh.vertices, None if mesh.is_points else mesh.triangles)
    except ValueError:
        return None
