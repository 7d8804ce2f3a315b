"""What the main viewport shows: the target, the template beside or over it, landmarks, colour maps.

:class:`Scene` owns the viewport's actors so the panels never add or remove VTK actors
themselves: they call ``set_target``, ``set_template_vertices``, ``set_landmarks``,
``show_map`` ... and the scene renders once per change. Moving vertices (registration frames,
expression previews, the timeline) writes into the existing point arrays and the display
normals (:func:`display_normals`, one sparse product). While the timeline moves fast, the
target's playback proxy stands in for it (:meth:`Scene.set_proxy_vertices`); the landmarks are
drawn in an :class:`faceapp.gui.overlay.OverlayLayer`, so changing them alone does not redraw
the scene under them.

The template is shown in the target's frame: overlaid on it (the conformed template once a fit
exists, else the template placed by the landmarks) or beside it (the source template, placed
by the same similarity and moved sideways by the face's width). Only the GUI thread calls it.
"""

from __future__ import annotations

import numpy as np

import faceapp.gui  # noqa: F401
import pyvista as pv

from faceapp.core.mesh import Mesh
from faceapp.gui.viewport import SKIN_COLOR, TEMPLATE_COLOR, mesh_to_polydata

TEMPLATE_MODES = ("hidden", "beside", "overlay")
LANDMARK_COLORS = {"placed": (76, 217, 100), "check": (255, 107, 61), "current": (255, 204, 0)}
LANDMARK_POINT_SIZE = 9.0
CURRENT_POINT_SIZE = 15.0
MAP_NAN_COLOR = "#7a7f87"
MAP_CMAP = "viridis"
DEVIATION_CMAP = "magma"


def incidence_matrix(triangles: np.ndarray, n_vertices: int):
    """(n_vertices, f) float32 scipy CSR: 1 where a vertex is a corner of a triangle (built once per mesh)."""
    from scipy import sparse

    triangles = np.asarray(triangles, dtype=np.int64)
    return sparse.csr_matrix(
        (np.ones(triangles.size, np.float32), (triangles.ravel(), np.repeat(np.arange(len(triangles)), 3))),
        shape=(n_vertices, len(triangles)))


def display_normals(vertices, triangles: np.ndarray, incidence) -> np.ndarray:
    """(N, 3) float32 unit area-weighted vertex normals for display.

    vertices  : (N, 3) float
    triangles : (f, 3) int
    incidence : :func:`incidence_matrix` of ``triangles``

    In float32 (half the memory traffic of :func:`faceapp.core.transfer.vertex_normals_batch`,
    which this matches to float32 precision): triangle cross products, summed per vertex by the
    incidence matrix.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = triangles
    a = v[f[:, 0]]
    e1 = v[f[:, 1]] - a
    e2 = v[f[:, 2]] - a
    cross = np.empty_like(e1)
    cross[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    cross[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    cross[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    normals = incidence @ cross
    length = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    return (normals / np.where(length > 0, length, 1.0)).astype(np.float32, copy=False)


def _similarity_matrix(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, rotation (3, 3), translation (3,)) of the least-squares similarity source -> target."""
    from faceapp.core.rigid import similarity_from_points

    s = similarity_from_points(source, target)
    return float(s.scale), np.asarray(s.rotation), np.asarray(s.translation)


class Scene:
    """The actors of one viewport (see the module docstring)."""

    def __init__(self, plotter, template=None):
        self.plotter = plotter
        self.template = template
        self.target: Mesh | None = None
        self.target_actor = None
        self.target_polydata: pv.PolyData | None = None
        self.template_mode = "hidden"
        self.template_level = "dense"
        self._template_data: dict[str, pv.PolyData] = {}
        self.template_actor = None
        self._template_placement = None  # (scale, rotation, translation) template -> target frame
        self._shown_level = None
        self._template_vertices = None  # overlay vertices of the current level (target frame), or None
        self._map = None  # (where, values, clim, title, cmap)
        self.landmark_actor = None
        self.current_actor = None
        from faceapp.gui.overlay import OverlayLayer

        self.overlay = OverlayLayer(plotter)  # the landmark markers' layer
        self.axes = None  # (up, forward) unit vectors of the target, once known
        self.beside_conformed = False  # beside: the conformed template (True) or the source (False)
        # the playback proxy (faceapp.session.timeline.PlaybackProxy) drawn instead of the target
        # while the timeline moves fast: its actor, data and normals' incidence, built on first use
        self._proxy = None
        self.proxy_actor = None
        self.proxy_polydata: pv.PolyData | None = None
        self._proxy_incidence = None
        self._template_hidden = None  # the template actor hidden while the proxy is drawn

    # ------------------------------------------------------------------ target
    def set_target(self, mesh: Mesh | None) -> None:
        """Show ``mesh`` as the target (None: no target); clears landmarks, map and template overlay."""
        self.plotter.remove_actor("target", render=False)
        self.drop_proxy()
        self.target, self.target_actor, self.target_polydata = mesh, None, None
        self._triangles = None
        self._template_vertices = None
        self._template_placement = None
        self._map = None
        self.axes = None
        self.set_landmarks(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), None, render=False)
        self._incidence = None
        if mesh is not None:
            self.target_polydata = mesh_to_polydata(mesh)
            if not mesh.is_points:
                triangles = np.asarray(mesh.triangles, dtype=np.int64)
                self._triangles = triangles
                self._incidence = incidence_matrix(triangles, mesh.n_vertices)
                self.target_polydata.point_data["Normals"] = self._normals(mesh.vertices)
                self.target_polydata.point_data.active_normals_name = "Normals"
            self.add_target_actor()
        self.update_template(render=False)

    def add_target_actor(self) -> None:
        self.drop_proxy()  # its style follows the target's (colours, map)
        mesh, polydata = self.target, self.target_polydata
        style = dict(name="target", reset_camera=False, render=False, show_scalar_bar=False)
        where_map = self._map is not None and self._map[0] == "target"
        if where_map:
            _, values, clim, _, cmap = self._map
            polydata.point_data["map"] = values
            style.update(scalars="map", clim=clim, cmap=cmap, nan_color=MAP_NAN_COLOR)
        elif "colors" in polydata.point_data:
            style.update(scalars="colors", rgb=True)
        else:
            style.update(color=SKIN_COLOR)
        if mesh.is_points:
            self.target_actor = self.plotter.add_mesh(polydata, style="points", point_size=4.0,
                                                      render_points_as_spheres=True, **style)
        else:
            # smooth shading from the point normals the scene keeps up to date (one sparse product
            # per frame, instead of VTK's normals filter re-running on every changed frame)
            self.target_actor = self.plotter.add_mesh(polydata, smooth_shading=False, specular=0.25,
                                                      specular_power=20, **style)
            self.target_actor.prop.interpolation = "gouraud"

    def _normals(self, vertices) -> np.ndarray:
        """(N, 3) float32 display normals of the target at ``vertices`` (:func:`display_normals`)."""
        return display_normals(vertices, self._triangles, self._incidence)

    def set_target_vertices(self, vertices, render: bool = True) -> None:
        """Move the target's vertices (an expression frame); (N, 3) float in the target's order."""
        if self.target_polydata is None:
            return
        self._show_full_target()
        self.target_polydata.points[:] = vertices
        self.target_polydata.points.Modified()
        if self._incidence is not None:
            normals = self.target_polydata.point_data["Normals"]
            normals[:] = self._normals(vertices)
            normals.Modified()
        self.target_polydata.Modified()
        if render:
            self.plotter.render()

    def reset_target_vertices(self, render: bool = True) -> None:
        if self.target is not None:
            self.set_target_vertices(self.target.vertices, render)

    # ------------------------------------------------------------------ playback proxy
    def proxy_drawable(self, proxy) -> bool:
        """Whether ``proxy`` can stand in for the target now (a target without a colour map on it)."""
        return proxy is not None and self.target is not None and self.target_actor is not None \
            and not (self._map is not None and self._map[0] == "target") \
            and proxy.n_vertices and int(proxy.vertex_index[-1]) < self.target.n_vertices

    @property
    def proxy_shown(self) -> bool:
        return self.proxy_actor is not None and bool(self.proxy_actor.GetVisibility())

    def set_proxy_vertices(self, proxy, vertices, render: bool = True) -> bool:
        """Draw the playback ``proxy`` at (m, 3) ``vertices`` in place of the target (hidden until
        the next :meth:`set_target_vertices`); False (nothing drawn) when it cannot stand in."""
        if not self.proxy_drawable(proxy):
            return False
        if proxy is not self._proxy or self.proxy_actor is None:
            self._build_proxy(proxy)
        data = self.proxy_polydata
        data.points[:] = vertices
        data.points.Modified()
        if self._proxy_incidence is not None:
            normals = data.point_data["Normals"]
            normals[:] = display_normals(vertices, proxy.triangles, self._proxy_incidence)
            normals.Modified()
        data.Modified()
        if not self.proxy_actor.GetVisibility():
            self.proxy_actor.prop.style = self.target_actor.prop.style  # wireframe follows the view
            self.proxy_actor.SetVisibility(True)
            self.target_actor.SetVisibility(False)
            # the template (static, beside or overlaid) waits for the full frame: its translucent
            # wireframe alone measured 45 ms a frame under software OpenGL, more than the proxy
            self._template_hidden = self.template_actor if self.template_actor is not None \
                and self.template_actor.GetVisibility() else None
            if self._template_hidden is not None:
                self._template_hidden.SetVisibility(False)
        if render:
            self.plotter.render()
        return True

    def _build_proxy(self, proxy) -> None:
        self.drop_proxy()
        mesh, full = self.target, self.target_polydata
        points = proxy.restrict(np.asarray(full.points))
        if mesh.is_points:
            data = pv.PolyData(points.copy())
        else:
            data = pv.PolyData.from_regular_faces(points.copy(), proxy.triangles)
        style = dict(name="target-proxy", reset_camera=False, render=False, show_scalar_bar=False, pickable=False)
        if "colors" in full.point_data:
            data.point_data["colors"] = proxy.restrict(np.asarray(full.point_data["colors"]))
            style.update(scalars="colors", rgb=True)
        else:
            style.update(color=SKIN_COLOR)
        if mesh.is_points:
            actor = self.plotter.add_mesh(data, style="points", point_size=4.0, render_points_as_spheres=True, **style)
        else:
            self._proxy_incidence = incidence_matrix(proxy.triangles, proxy.n_vertices)
            data.point_data["Normals"] = display_normals(points, proxy.triangles, self._proxy_incidence)
            data.point_data.active_normals_name = "Normals"
            # no specular highlight while moving: ~20% of a proxy frame's shading under llvmpipe
            actor = self.plotter.add_mesh(data, smooth_shading=False, specular=0.0, **style)
            actor.prop.interpolation = "gouraud"
        actor.SetVisibility(False)
        self._proxy, self.proxy_actor, self.proxy_polydata = proxy, actor, data

    def _show_full_target(self) -> None:
        if self.proxy_actor is not None and self.proxy_actor.GetVisibility():
            self.proxy_actor.SetVisibility(False)
            if self.target_actor is not None:
                self.target_actor.SetVisibility(True)
        if self._template_hidden is not None:
            self._template_hidden.SetVisibility(True)
            self._template_hidden = None

    def drop_proxy(self) -> None:
        """Remove the proxy's actor (rebuilt on the next proxy frame)."""
        if self.proxy_actor is not None:
            self.plotter.remove_actor("target-proxy", render=False)
        if self._template_hidden is not None:
            self._template_hidden.SetVisibility(True)
            self._template_hidden = None
        self._proxy = self.proxy_actor = self.proxy_polydata = self._proxy_incidence = None

    # ------------------------------------------------------------------ template
    def set_template_mode(self, mode: str, render: bool = True) -> None:
        if mode not in TEMPLATE_MODES:
            raise ValueError(f"template mode must be one of {TEMPLATE_MODES}")
        self.template_mode = mode
        self.update_template(render)

    def set_template_placement(self, source_points, target_points, render: bool = True) -> None:
        """Place the source template in the target frame by the similarity of matching points
        (template landmarks -> placed landmarks, or template neutral -> conformed template)."""
        if len(source_points) < 4:
            self._template_placement = None
        else:
            self._template_placement = _similarity_matrix(np.asarray(source_points), np.asarray(target_points))
        self.update_template(render)

    def set_template_vertices(self, vertices, level: str = "dense", render: bool = True) -> None:
        """Overlay vertices of the template ``level`` in the target frame (None: the placed source)."""
        self.template_level = level
        self._template_vertices = None if vertices is None else np.asarray(vertices, dtype=np.float64)
        if self.template_mode == "overlay" and vertices is not None and self.template_actor is not None \
                and self._shown_level == level:
            data = self._template_data[level]
            data.points[:] = self._template_vertices
            data.points.Modified()
            data.Modified()
            if render:
                self.plotter.render()
            return
        self.update_template(render)

    @property
    def template_shown(self) -> bool:
        return self.template_actor is not None

    def template_points(self) -> np.ndarray | None:
        """(n, 3) float the template as drawn now (None when hidden)."""
        if self.template_actor is None:
            return None
        return np.asarray(self._template_data[self._shown_level].points).copy()

    def _placement(self) -> tuple[float, np.ndarray, np.ndarray]:
        """Template -> target frame: the set similarity, else from the target's axes and size."""
        if self._template_placement is not None:
            return self._template_placement
        template = self.template.dense.neutral
        t_low, t_high = template.min(axis=0), template.max(axis=0)
        if self.target is None:
            return 1.0, np.eye(3), np.zeros(3)
        up, forward = self.axes if self.axes is not None else (np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
        right = np.cross(up, forward)
        rotation = np.column_stack([right, up, forward])
        bounds = self.target.bounds
        extent = np.abs(rotation.T @ (bounds[1] - bounds[0]))  # along right, up, forward
        scale = 0.55 * extent[1] / max(t_high[1] - t_low[1], 1e-12)
        centre = bounds.mean(axis=0) + forward * 0.5 * extent[2] * 0.5
        translation = centre - scale * rotation @ (0.5 * (t_low + t_high))
        return scale, rotation, translation

    def update_template(self, render: bool = True) -> None:
        self.plotter.remove_actor("template", render=False)
        self.template_actor = None
        self._shown_level = None
        if self.template is None or self.template_mode == "hidden" or self.target is None:
            if render:
                self.plotter.render()
            return
        level = self.template.level(self.template_level if self.template_mode == "overlay" else "dense")
        if level.name not in self._template_data:
            self._template_data[level.name] = mesh_to_polydata(Mesh.from_triangles(level.neutral, level.triangles))
        data = self._template_data[level.name]
        scale, rotation, translation = self._placement()
        placed = scale * np.asarray(level.neutral) @ rotation.T + translation
        style = dict(name="template", reset_camera=False, render=False, show_scalar_bar=False)
        if self.template_mode == "overlay":
            data.points[:] = self._template_vertices if self._template_vertices is not None and \
                len(self._template_vertices) == level.n_vertices else placed
            # opaque: a translucent wireframe measured 1.6x the cost (40 vs 25 ms a frame, llvmpipe)
            style.update(color=TEMPLATE_COLOR, style="wireframe", line_width=1.0)
        else:
            width = (np.asarray(self.target.bounds[1]) - np.asarray(self.target.bounds[0]))
            right = rotation[:, 0]
            offset = right * (0.5 * abs(width @ right) + 0.6 * scale * np.ptp(level.neutral[:, 0]))
            shown = placed
            if self.beside_conformed and self._template_vertices is not None and \
                    len(self._template_vertices) == level.n_vertices:
                shown = self._template_vertices
            data.points[:] = shown - offset  # beside, on the viewer's left of the target
            style.update(color=TEMPLATE_COLOR, smooth_shading=True, specular=0.2)
        data.points.Modified()
        if self._map is not None and self._map[0] == "template" and len(self._map[1]) == level.n_vertices:
            _, values, clim, _, cmap = self._map
            data.point_data["map"] = values
            style.pop("color")
            style.update(scalars="map", clim=clim, cmap=cmap, nan_color=MAP_NAN_COLOR)
            if self.template_mode == "overlay":
                style.update(style="surface", opacity=1.0)
        self.template_actor = self.plotter.add_mesh(data, **style)
        self._shown_level = level.name
        if render:
            self.plotter.render()

    # ------------------------------------------------------------------ landmarks
    def set_landmarks(self, points, colors, current=None, render: bool = True) -> None:
        """Draw landmarks: (m, 3) positions with (m, 3) uint8 colours, and the current one bigger.

        They are drawn in the :class:`faceapp.gui.overlay.OverlayLayer`, so a landmark change
        alone redraws the markers over a copy of the scene instead of the whole scene."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        overlay = self.overlay
        overlay.remove(self.landmark_actor)
        overlay.remove(self.current_actor)
        self.landmark_actor = self.current_actor = None
        if len(points):
            self.landmark_actor = overlay.add_points(points, colors=colors, point_size=LANDMARK_POINT_SIZE)
        if current is not None:
            self.current_actor = overlay.add_points(current, color=LANDMARK_COLORS["current"],
                                                    point_size=CURRENT_POINT_SIZE)
        if render:
            self.render()

    def render(self) -> None:
        """Render the viewport (only the overlay when nothing under it changed)."""
        self.overlay.render()

    # ------------------------------------------------------------------ colour maps
    def show_map(self, where: str | None, values=None, clim=None, title: str = "", cmap: str = MAP_CMAP,
                 render: bool = True) -> None:
        """Colour the ``where`` ("target" or "template") mesh by (n,) ``values`` (NaN: no value)
        within ``clim`` (lo, hi), with a scalar bar titled ``title``; ``where=None`` removes the map."""
        for name in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(name, render=False)
        self._map = None if where is None else (where, np.asarray(values, dtype=np.float64), tuple(clim), title, cmap)
        if self.target is not None:
            self.add_target_actor()
        self.update_template(render=False)
        actor = {"target": self.target_actor, "template": self.template_actor}.get(where)
        if where is not None and actor is not None:
            self.plotter.add_scalar_bar(title=title or " ", mapper=actor.mapper, vertical=True, n_labels=5,
                                        fmt="%.3g", position_x=0.88, position_y=0.2, height=0.6, width=0.06,
                                        title_font_size=12, label_font_size=11, color="white", render=False)
        if render:
            self.plotter.render()

    def set_map_range(self, clim, render: bool = True) -> None:
        """Change the shown map's range (lo, hi) without rebuilding it."""
        if self._map is None:
            return
        where, values, _, title, cmap = self._map
        self._map = (where, values, tuple(clim), title, cmap)
        actor = {"target": self.target_actor, "template": self.template_actor}.get(where)
        if actor is not None:
            actor.mapper.scalar_range = tuple(clim)
        if render:
            self.plotter.render()

    @property
    def map_state(self):
        """(where, values, clim, title, cmap) of the shown map, or None."""
        return self._map
