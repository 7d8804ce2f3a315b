"""Drawing faceapp meshes in a pyvista plotter (the viewport of the main window).

Conversion from :class:`faceapp.core.mesh.Mesh` to ``pyvista.PolyData`` keeps the mesh's
own vertex order and polygons, so a later update can write new positions straight into the
points array (``polydata.points[:] = vertices; plotter.render()``).
"""

from __future__ import annotations

import numpy as np

import faceapp.gui  # noqa: F401  (sets QT_API before pyvista/qtpy are imported)
import pyvista as pv

from faceapp.core.mesh import Mesh

SKIN_COLOR = "#d9b59a"
TEMPLATE_COLOR = "#a9c4de"
BACKGROUND_BOTTOM = "#1f2329"
BACKGROUND_TOP = "#4b5360"
POINT_SIZE = 4.0


def polygon_cells(mesh: Mesh) -> np.ndarray:
    """(f + k,) int: VTK's padded polygon list ``[c0, i0, i1, ..., c1, j0, ...]`` of ``mesh``."""
    sizes = mesh.face_sizes
    padded = np.empty(mesh.face_vertices.size + sizes.size, dtype=np.int64)
    starts = mesh.face_offsets[:-1] + np.arange(sizes.size)
    is_size = np.zeros(padded.size, dtype=bool)
    is_size[starts] = True
    padded[is_size] = sizes
    padded[~is_size] = mesh.face_vertices
    return padded


def mesh_to_polydata(mesh: Mesh) -> pv.PolyData:
    """The mesh as PolyData: same points in the same order, its polygons (none for a point cloud).

    Per-vertex colours, when present, are attached as the ``"colors"`` point array (uint8 RGB).
    """
    if mesh.is_points:
        polydata = pv.PolyData(mesh.vertices.copy())
    else:
        polydata = pv.PolyData(mesh.vertices.copy(), polygon_cells(mesh))
    if mesh.colors is not None:
        polydata.point_data["colors"] = np.clip(np.rint(mesh.colors[:, :3] * 255), 0, 255).astype(np.uint8)
    return polydata


def add_mesh_actor(plotter, mesh: Mesh, name: str, color: str = SKIN_COLOR):
    """Add (or replace) the actor ``name`` showing ``mesh``; returns (actor, polydata).

    Surfaces are smooth shaded; point clouds are drawn as round points. Per-vertex colours
    of the file are used when present.
    """
    polydata = mesh_to_polydata(mesh)
    style = dict(name=name, reset_camera=False, show_scalar_bar=False, render=False)
    if "colors" in polydata.point_data:
        style.update(scalars="colors", rgb=True)
    else:
        style.update(color=color)
    if mesh.is_points:
        actor = plotter.add_mesh(polydata, style="points", point_size=POINT_SIZE,
                                 render_points_as_spheres=True, **style)
    else:
        actor = plotter.add_mesh(polydata, smooth_shading=True, specular=0.25, specular_power=20,
                                 **style)
    return actor, polydata


def frame_camera(plotter, bounds: np.ndarray, up: np.ndarray | None = None,
                 forward: np.ndarray | None = None) -> None:
    """Point the camera at the middle of ``bounds`` (2, 3), looking against ``forward``.

    up, forward : (3,) float unit axes of the shown object (default: Y up, +Z forward, the
    template's convention); the camera sits on the ``forward`` side so it sees the face.
    Does not render: the caller renders once when the scene is ready.
    """
    bounds = np.asarray(bounds, dtype=np.float64).reshape(2, 3)
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    forward = np.array([0.0, 0.0, 1.0]) if forward is None else np.asarray(forward, dtype=np.float64)
    centre = bounds.mean(axis=0)
    size = max(float(np.linalg.norm(bounds[1] - bounds[0])), 1e-12)
    plotter.camera_position = [tuple(centre + forward * 2.0 * size), tuple(centre), tuple(up)]
    plotter.reset_camera(render=False)
    plotter.reset_camera_clipping_range()
