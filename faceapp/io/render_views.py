"""Off-screen renderings of a target for the landmark detector (pyvista / VTK, no Qt).

:class:`ViewRenderer` keeps one off-screen plotter with the target loaded and renders it
through any :class:`faceapp.core.landmark_detection.OrthoView`: plain smooth shading, a
uniform skin-like colour and two camera-fixed lights (key and fill), orthographic
projection. It returns the RGB image and the depth buffer (distance from the view's camera
plane along its forward axis, NaN where nothing was drawn), which is all the core needs to
back-project 2D points onto the surface.

Point clouds are drawn as flat splats about twice the point spacing wide, lit through the
points' normals (the file's, else PCA estimates), so they read as a closed, shaded surface.
"""

from __future__ import annotations

import numpy as np

from faceapp.core.landmark_detection import OrthoView
from faceapp.core.mesh import Mesh

SKIN_COLOR = (0.80, 0.68, 0.60)
# camera-light positions (camera coordinates: +z towards the viewer, +y up) and intensities
_LIGHTS = (((0.5, 0.6, 1.0), 0.75), ((-0.7, -0.2, 1.0), 0.35))
_AMBIENT = 0.15


def _import_pyvista():
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def point_spacing(points: np.ndarray, neighbours: int = 8) -> float:
    """Typical distance between neighbouring points of a cloud: ``sqrt`` of the surface area
    per point, from the median radius holding ``neighbours`` neighbours (at most 20,000 samples)."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if len(points) <= neighbours:
        return 0.0
    sample = points if len(points) <= 20000 else points[np.random.default_rng(0).choice(len(points), 20000, replace=False)]
    distance, _ = cKDTree(points).query(sample, k=neighbours + 1)
    radius = float(np.median(distance[:, -1]))
    return float(np.sqrt(np.pi * radius ** 2 / neighbours))


def _read_buffer(window, depth: bool) -> np.ndarray:
    """(h, w, c) array of the back buffer just rendered (row 0 at the top), without re-rendering."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

    grab = vtkWindowToImageFilter()
    grab.SetInput(window)
    grab.ReadFrontBufferOff()
    grab.ShouldRerenderOff()
    if depth:
        grab.SetInputBufferTypeToZBuffer()
    else:
        grab.SetInputBufferTypeToRGB()
    grab.Update()
    output = grab.GetOutput()
    w, h, _ = output.GetDimensions()
    array = vtk_to_numpy(output.GetPointData().GetScalars())
    return array.reshape(h, w, -1)[::-1]


class ViewRenderer:
    """Renders one target (mesh or point cloud) from many orthographic views.

    mesh : the target; polygons are drawn fan-triangulated, a point cloud as splats.
    size : image width = height in pixels (every view given to :meth:`render` must match).
    """

    def __init__(self, mesh: Mesh, size: int = 320, color=SKIN_COLOR):
        pv = _import_pyvista()
        self.size = int(size)
        self._plotter = pv.Plotter(off_screen=True, window_size=(self.size, self.size))
        self._plotter.set_background("black")
        self._plotter.remove_all_lights()
        for position, intensity in _LIGHTS:
            light = pv.Light(position=position, focal_point=(0, 0, 0), intensity=intensity,
                             light_type="camera light")
            self._plotter.add_light(light)
        self._spacing = 0.0
        if mesh.is_points:
            # flat splats lit by the points' own (file or PCA) normals read as a smooth surface
            self._spacing = point_spacing(mesh.vertices)
            data = pv.PolyData(mesh.vertices)
            data.point_data["Normals"] = mesh.vertex_normal_estimate
            data.GetPointData().SetActiveNormals("Normals")
            self._actor = self._plotter.add_mesh(data, color=color, style="points", point_size=4,
                                                 render_points_as_spheres=False, smooth_shading=True, ambient=_AMBIENT,
                                                 diffuse=0.85, specular=0.05, lighting=True)
        else:
            triangles = mesh.triangles
            cells = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
            data = pv.PolyData(mesh.vertices, cells)
            data = data.compute_normals(cell_normals=False, point_normals=True, split_vertices=False,
                                        consistent_normals=False, auto_orient_normals=False)
            self._actor = self._plotter.add_mesh(data, color=color, smooth_shading=True, ambient=_AMBIENT,
                                                 diffuse=0.85, specular=0.05)
        self._plotter.renderer.SetTwoSidedLighting(True)
        self._camera = self._plotter.camera
        self._camera.parallel_projection = True

    def render(self, view: OrthoView) -> tuple[np.ndarray, np.ndarray]:
        """Render ``view``; returns ((size, size, 3) uint8 RGB, (size, size) float depth, NaN = empty)."""
        if view.width != self.size or view.height != self.size:
            raise ValueError(f"view is {view.width}x{view.height}, renderer is {self.size}x{self.size}")
        camera = self._camera
        camera.focal_point = tuple(view.center)
        camera.position = tuple(view.camera_position)
        camera.up = tuple(view.up)
        camera.parallel_scale = 0.5 * view.height * view.pixel_size
        near, far = view.clip
        camera.clipping_range = (near, far)
        if self._spacing > 0:
            self._actor.prop.point_size = float(np.clip(2.0 * self._spacing / view.pixel_size, 1.0, 40.0))
        window = self._plotter.render_window
        window.Render()
        image = _read_buffer(window, depth=False)[..., :3].astype(np.uint8)
        zbuffer = _read_buffer(window, depth=True)[..., 0].astype(np.float64)
        # orthographic z-buffer in [0, 1] is linear in depth between the clipping planes
        depth = near + zbuffer * (far - near)
        depth[zbuffer >= 1.0 - 1e-7] = np.nan
        return np.ascontiguousarray(image), depth

    def close(self) -> None:
        self._plotter.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
