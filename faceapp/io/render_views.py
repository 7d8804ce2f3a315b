"""Off-screen renderings of a target for the landmark detector (pyvista / VTK, no Qt).

:class:`ViewRenderer` keeps one off-screen plotter with the target loaded and renders it
through any :class:`faceapp.core.landmark_detection.OrthoView`: plain smooth shading, a
uniform skin-like colour and two camera-fixed lights (key and fill), orthographic
projection. It returns the RGB image and the depth buffer (distance from the view's camera
plane along its forward axis, NaN where nothing was drawn), which is all the core needs to
back-project 2D points onto the surface.

Point clouds are drawn as flat splats about three times the point spacing wide, lit through
the points' normals (the file's, else PCA estimates), so they read as a closed, shaded surface.
Stray outliers are left out and the noise across the surface is smoothed away first
(:func:`faceapp.core.geometry.cleaned_cloud`): on a noisy cloud the detector otherwise reads the
speckled shading and gaps, not the face (measured: the brows 4-7% of face size off). A cloud too
sparse for the view (splats wider than :data:`FRONT_MESH_SPLATS` pixels) is drawn as the
triangulation of its front points (:func:`faceapp.core.geometry.front_triangulation`) at their
own positions.
"""

from __future__ import annotations

import numpy as np

from faceapp.core.landmark_detection import OrthoView
from faceapp.core.mesh import Mesh

SKIN_COLOR = (0.80, 0.68, 0.60)
SPLAT_WIDTH = 3.2            # a cloud's splats, in point spacings (2: gaps show between random points)
#: a view in which a cloud's splats would be wider than this many pixels (a sparse cloud, or one
#: zoomed into) draws the triangulation of the cloud's front points instead (squares that large
#: hide the eyes and lips)
FRONT_MESH_SPLATS = 9.0
# camera-light positions (camera coordinates: +z towards the viewer, +y up) and intensities
_LIGHTS = (((0.5, 0.6, 1.0), 0.75), ((-0.7, -0.2, 1.0), 0.35))
_AMBIENT = 0.15


def _import_pyvista():
    import pyvista as pv  # every plotter here is created with off_screen=True (never the global switch)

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
    size : the initial image size in pixels; each view is rendered at its own (square) size.

    Large targets are drawn at the detail a view needs (software OpenGL spends its time per
    triangle): whole-object views of a mesh above ``PROXY_ABOVE`` triangles draw a
    quadric-clustered proxy (a cloud is drawn through at most ``CLOUD_POINTS`` of its points); views
    zoomed onto part of the object draw only the full-resolution elements within the view's
    width of its centre (the face and what surrounds it; the depth buffer still comes from
    the real surface there).
    """

    PROXY_ABOVE = 150_000
    CLOUD_POINTS = 100_000        # a bigger cloud is drawn through a random subset this large
    LOCAL_ABOVE = 20_000

    def __init__(self, mesh: Mesh, size: int = 320, color=SKIN_COLOR):
        from scipy.spatial import cKDTree

        pv = _import_pyvista()
        self.size = int(size)
        self._pv = pv
        self._color = color
        self._plotter = pv.Plotter(off_screen=True, window_size=(self.size, self.size))
        self._plotter.set_background("black")
        self._plotter.remove_all_lights()
        for position, intensity in _LIGHTS:
            light = pv.Light(position=position, focal_point=(0, 0, 0), intensity=intensity,
                             light_type="camera light")
            self._plotter.add_light(light)
        self._plotter.renderer.SetTwoSidedLighting(True)
        self._camera = self._plotter.camera
        self._camera.parallel_projection = True
        self._points = mesh.is_points
        mesh = mesh.welded()[0]     # a texture seam's repeated vertices would show as a crease
        self._vertices = mesh.vertices
        # a cloud is lit through its point normals; a mesh's actors get VTK's own normals
        self._normals = None
        if self._points:
            from faceapp.core.geometry import cleaned_cloud

            drawn = np.arange(mesh.n_vertices)
            if len(drawn) > self.CLOUD_POINTS:     # more points than the views have pixels
                drawn = np.sort(np.random.default_rng(0).choice(len(drawn), self.CLOUD_POINTS, replace=False))
            kept, self._vertices, self._normals = cleaned_cloud(mesh.vertices[drawn])
            self._raw = np.asarray(mesh.vertices, dtype=np.float64)[drawn[kept]]   # for front meshes
            self._reach = None
            if mesh.vertex_normals is not None:
                self._normals = mesh.vertex_normal_estimate[drawn[kept]]
            self._elements = np.arange(len(kept))[:, None]
            centres = self._vertices
            self._spacing = point_spacing(self._vertices)
        else:
            self._elements = mesh.oriented_triangles
            centres = mesh.vertices[self._elements].mean(axis=1) if len(self._elements) else np.zeros((0, 3))
            self._spacing = 0.0
        self._centres = cKDTree(centres) if len(self._elements) > self.LOCAL_ABOVE else None
        self._diameter = float(np.linalg.norm(np.ptp(self._vertices, axis=0))) if len(self._vertices) else 0.0
        self._actors: dict[str, tuple] = {}        # level -> (actor, point spacing), made when first needed
        self._local_key = None

    # ------------------------------------------------------------------ levels of detail
    def _add(self, which, spacing: float):
        """An actor drawing elements ``which`` (triangles, or points of a cloud)."""
        pv = self._pv
        if self._points:
            data = pv.PolyData(self._vertices[which])
            data.point_data["Normals"] = self._normals[which]
            data.GetPointData().SetActiveNormals("Normals")
            # flat splats lit by the points' own (file or PCA) normals read as a smooth surface
            actor = self._plotter.add_mesh(data, color=self._color, style="points", point_size=4,
                                           render_points_as_spheres=False, smooth_shading=True, ambient=_AMBIENT,
                                           diffuse=0.85, specular=0.05, lighting=True)
        else:
            triangles = self._elements[which]
            used, compact = np.unique(triangles, return_inverse=True)
            cells = np.hstack([np.full((len(triangles), 1), 3), compact.reshape(-1, 3)]).ravel()
            data = pv.PolyData(self._vertices[used], cells)
            data = data.compute_normals(cell_normals=False, point_normals=True, split_vertices=False,
                                        consistent_normals=False, auto_orient_normals=False)
            actor = self._plotter.add_mesh(data, color=self._color, smooth_shading=True, ambient=_AMBIENT,
                                           diffuse=0.85, specular=0.05)
        return actor, spacing

    def _proxy(self):
        """The whole-object level of a big mesh (a cloud has at most CLOUD_POINTS points drawn)."""
        if "proxy" not in self._actors:
            self._actors["proxy"] = (self._clustered_proxy(), 0.0)
        return "proxy"

    def _clustered_proxy(self, which=None, divisions: int | None = None):
        """A quadric-clustered copy of a big mesh (or of triangles ``which``): by default about
        PROXY_ABOVE / 2 triangles, else ``divisions`` cells along each axis."""
        from vtkmodules.vtkFiltersCore import vtkQuadricClustering

        pv = self._pv
        triangles = self._elements if which is None else self._elements[which]
        cells = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
        full = pv.PolyData(self._vertices, cells)
        if divisions is None:
            divisions = int(np.sqrt(self.PROXY_ABOVE / 2.0) * 1.2)
        divisions = int(np.clip(divisions, 32, 512))
        cluster = vtkQuadricClustering()
        cluster.SetInputData(full)
        cluster.SetNumberOfXDivisions(divisions)
        cluster.SetNumberOfYDivisions(divisions)
        cluster.SetNumberOfZDivisions(divisions)
        cluster.Update()
        data = pv.wrap(cluster.GetOutput()).compute_normals(cell_normals=False, point_normals=True,
                                                            split_vertices=False, consistent_normals=False,
                                                            auto_orient_normals=False)
        return self._plotter.add_mesh(data, color=self._color, smooth_shading=True, ambient=_AMBIENT,
                                      diffuse=0.85, specular=0.05)

    def _level_for(self, view: OrthoView) -> str:
        extent = view.pixel_size * view.width
        if self._centres is not None and extent < 0.6 * self._diameter:
            key = (tuple(np.round(view.center / (0.05 * extent)).astype(int)), round(float(np.log(extent)), 1))
            if key != self._local_key:
                if "local" in self._actors:
                    self._plotter.remove_actor(self._actors.pop("local")[0])
                which = np.asarray(self._centres.query_ball_point(view.center, 0.8 * extent), dtype=np.int64)
                if len(which) == 0:
                    which = np.arange(len(self._elements))
                if not self._points and len(which) > self.PROXY_ABOVE:
                    # more triangles than pixels: cluster them at about one pixel
                    self._actors["local"] = (self._clustered_proxy(which, int(1.6 * extent / view.pixel_size)), 0.0)
                else:
                    self._actors["local"] = self._add(which, self._spacing)
                self._local_key = key
            return "local"
        if not self._points and len(self._elements) > self.PROXY_ABOVE:
            return self._proxy()
        if "full" not in self._actors:
            self._actors["full"] = self._add(np.arange(len(self._elements)), self._spacing)
        return "full"

    def _front_mesh(self, view: OrthoView) -> str | None:
        """The level "front": the triangulated front of a cloud too sparse for ``view`` (None when
        its splats are small enough, or nothing is at the front)."""
        from faceapp.core.geometry import front_triangulation, kd_tree

        if not self._points or SPLAT_WIDTH * self._spacing / view.pixel_size <= FRONT_MESH_SPLATS:
            return None
        if self._reach is None:
            k = min(7, len(self._raw))
            self._reach = kd_tree(self._raw).query(self._raw, k=k)[0].reshape(len(self._raw), k)[:, k - 1]
        camera = (self._raw - view.center) @ np.stack([view.right, view.up, view.forward], axis=1)
        half = 0.5 * view.width * view.pixel_size + 2.0 * self._spacing
        inside = np.flatnonzero((np.abs(camera[:, 0]) <= half) & (np.abs(camera[:, 1]) <= half))
        visible, triangles = front_triangulation(camera[inside], self._reach[inside], 2.0 * self._spacing,
                                                 8.0 * self._spacing)
        if len(triangles) == 0:
            return None
        front = inside[visible]
        corners = camera[front][triangles]
        away = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])[:, 2] > 0
        triangles[away] = triangles[away][:, [0, 2, 1]]              # wind them all to face the camera
        cells = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
        data = self._pv.PolyData(self._raw[front], cells).compute_normals(
            cell_normals=False, point_normals=True, split_vertices=False, consistent_normals=False,
            auto_orient_normals=False)
        if "front" in self._actors:
            self._plotter.remove_actor(self._actors.pop("front")[0])
        actor = self._plotter.add_mesh(data, color=self._color, smooth_shading=True, ambient=_AMBIENT,
                                       diffuse=0.85, specular=0.05)
        self._actors["front"] = (actor, 0.0)
        return "front"

    # ------------------------------------------------------------------ rendering
    def render(self, view: OrthoView) -> tuple[np.ndarray, np.ndarray]:
        """Render ``view``; returns ((size, size, 3) uint8 RGB, (size, size) float depth, NaN = empty)."""
        if view.width != view.height or not 16 <= view.width <= 4096:
            raise ValueError(f"views must be square, 16 to 4096 pixels; got {view.width}x{view.height}")
        window = self._plotter.render_window
        if tuple(window.GetSize()) != (view.width, view.height):
            window.SetSize(view.width, view.height)
        level = self._front_mesh(view) or self._level_for(view)
        for name, (actor, _) in self._actors.items():
            actor.SetVisibility(name == level)
        actor, spacing = self._actors[level]
        camera = self._camera
        camera.focal_point = tuple(view.center)
        camera.position = tuple(view.camera_position)
        camera.up = tuple(view.up)
        camera.parallel_scale = 0.5 * view.height * view.pixel_size
        near, far = view.clip
        camera.clipping_range = (near, far)
        if spacing > 0:
            actor.prop.point_size = float(np.clip(SPLAT_WIDTH * spacing / view.pixel_size, 1.0, 40.0))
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
