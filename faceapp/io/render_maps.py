"""Off-screen pictures of transferred expressions: deviation colour maps and textured faces.

The paper's figure 6 as an image export: for a few shapes, the source and the target in that
expression, and below each the per-vertex deviation magnitude as a colour map (cold: no
motion, hot: the shape's largest). :func:`render_mesh` draws one view of a mesh (shaded, per
vertex colours or scalars) and returns the RGB image; :func:`write_deviation_maps` lays out
the grid and writes a PNG atomically. pyvista is used off screen only (no Qt, no window).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from faceapp.core.mesh import Mesh

BACKGROUND = (0.12, 0.12, 0.14)
SKIN = (0.80, 0.68, 0.60)


def deviation_colors(magnitude, vmax: float | None = None) -> np.ndarray:
    """(N, 3) float RGB in [0, 1] of per-vertex deviation magnitudes (N,): blue (0) to red (vmax)."""
    m = np.asarray(magnitude, dtype=np.float64)
    top = float(np.max(m)) if vmax is None else float(vmax)
    t = np.clip(m / top, 0.0, 1.0) if top > 0 else np.zeros_like(m)
    # a compact blue-cyan-yellow-red ramp (cold to hot)
    stops = np.array([[0.10, 0.20, 0.75], [0.10, 0.75, 0.90], [0.95, 0.90, 0.20], [0.85, 0.10, 0.10]])
    x = t * (len(stops) - 1)
    k = np.minimum(x.astype(int), len(stops) - 2)
    f = (x - k)[:, None]
    return stops[k] * (1 - f) + stops[k + 1] * f


def render_mesh(mesh: Mesh, positions=None, colors=None, *, front=(0, 0, 1), up=(0, 1, 0), focus=None,
                size=(400, 400), zoom: float = 1.0) -> np.ndarray:
    """(h, w, 3) uint8: one orthographic view of ``mesh`` (a point cloud as points).

    positions : (N, 3) float vertex positions to draw (default the mesh's)
    colors    : (N, 3) float RGB in [0, 1] per vertex (default a skin tone)
    front     : direction from the face towards the camera; up: screen up
    focus     : (m, 3) float points the view is framed on (default all vertices)
    """
    import pyvista as pv

    p = mesh.vertices if positions is None else np.asarray(positions, dtype=np.float64)
    front = np.asarray(front, dtype=np.float64) / np.linalg.norm(front)
    up = np.asarray(up, dtype=np.float64)
    focus = p if focus is None else np.asarray(focus, dtype=np.float64)
    centre = 0.5 * (focus.min(axis=0) + focus.max(axis=0))
    extent = float(np.linalg.norm(np.ptp(focus, axis=0)))
    plotter = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        plotter.set_background(BACKGROUND)
        if mesh.is_points:
            data = pv.PolyData(p)
        else:
            faces = np.insert(mesh.face_vertices, mesh.face_offsets[:-1], mesh.face_sizes)
            data = pv.PolyData(p, faces)
        kwargs = {"smooth_shading": not mesh.is_points, "specular": 0.15}
        if colors is not None:
            data.point_data["rgb"] = np.clip(np.asarray(colors, dtype=np.float64), 0, 1)
            kwargs.update(scalars="rgb", rgb=True)
        else:
            kwargs.update(color=SKIN)
        if mesh.is_points:
            kwargs.update(point_size=3, render_points_as_spheres=False)
        plotter.add_mesh(data, **kwargs)
        plotter.enable_parallel_projection()
        plotter.camera.focal_point = centre
        plotter.camera.position = centre + front * extent * 3
        plotter.camera.up = up
        plotter.camera.parallel_scale = 0.55 * extent / zoom
        plotter.camera.clipping_range = (extent * 0.5, extent * 6)
        image = plotter.screenshot(return_img=True)
    finally:
        plotter.close()
    return np.asarray(image)[..., :3]


def write_deviation_maps(path, names, source_mesh: Mesh, source_deltas, target_mesh: Mesh, target_deltas, *,
                         source_view=None, target_view=None, size: int = 300) -> Path:
    """Write the paper's figure 6 for ``names``: rows source, target, source map, target map.

    source_deltas : (k, n, 3) float on ``source_mesh``; target_deltas: (k, N, 3) on ``target_mesh``
    source_view, target_view : {"front", "up", "focus"} for :func:`render_mesh`
    Returns the path written (PNG, atomically).
    """
    from pathlib import Path

    import imageio.v3 as iio

    from faceapp.io.atomic import atomic_output

    source_view = source_view or {}
    target_view = target_view or {}
    columns = []
    for k, _ in enumerate(names):
        ds = np.asarray(source_deltas[k], dtype=np.float64)
        dt = np.asarray(target_deltas[k], dtype=np.float64)
        ms, mt = np.linalg.norm(ds, axis=1), np.linalg.norm(dt, axis=1)
        cells = [render_mesh(source_mesh, source_mesh.vertices + ds, size=(size, size), **source_view),
                 render_mesh(target_mesh, target_mesh.vertices + dt, size=(size, size), **target_view),
                 render_mesh(source_mesh, source_mesh.vertices + ds, deviation_colors(ms), size=(size, size),
                             **source_view),
                 render_mesh(target_mesh, target_mesh.vertices + dt, deviation_colors(mt), size=(size, size),
                             **target_view)]
        columns.append(np.concatenate(cells, axis=0))
    image = np.concatenate(columns, axis=1)
    path = Path(path)
    with atomic_output(path) as temp:
        iio.imwrite(temp, image, extension=".png")
    return path
