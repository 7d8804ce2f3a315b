"""A drawing layer over the main viewport whose changes do not redraw the scene under it.

Landmark markers change on every click and every drag step while the target under them (up to
hundreds of thousands of triangles, drawn by software OpenGL under Xvfb) does not. The
:class:`OverlayLayer` draws its actors in a second renderer on layer 1 of the viewport's render
window, sharing the camera and reading the main renderer's depth (markers hidden behind the
surface stay hidden). While it holds actors, the main renderer's colour and depth are copied
after each of its frames, together with a signature of what it drew (camera, size, every prop
and its data's modification times); :meth:`OverlayLayer.render` then redraws only the overlay
over that copy when the signature is unchanged, and falls back to a full render otherwise, so a
stale picture can never be shown. Measured on a 100k-triangle target: a marker change drawn in
about 15 ms instead of about 100 ms; the copy costs about 20 ms per full frame while markers
are shown (none otherwise).
"""

from __future__ import annotations

import faceapp.gui  # noqa: F401
from vtkmodules.vtkCommonCore import vtkCommand, vtkFloatArray, vtkUnsignedCharArray
from vtkmodules.vtkRenderingCore import vtkRenderer


class OverlayLayer:
    """Actors drawn over ``plotter``'s scene (see the module docstring).

    plotter : the pyvista(qt) plotter of the main viewport
    """

    def __init__(self, plotter):
        self.plotter = plotter
        self.renderer = vtkRenderer()
        self.renderer.SetLayer(1)
        self.renderer.InteractiveOff()
        self.renderer.SetPreserveColorBuffer(True)
        self.renderer.SetPreserveDepthBuffer(True)
        window = plotter.render_window
        window.SetNumberOfLayers(max(2, window.GetNumberOfLayers()))
        window.AddRenderer(self.renderer)
        self._colour = vtkUnsignedCharArray()
        self._depth = vtkFloatArray()
        self._signature = None  # what the copied frame shows, or None (no valid copy)
        self._restoring = False
        self.fast_renders = 0  # renders that redrew the overlay only (tests, benchmarks)
        plotter.renderer.AddObserver(vtkCommand.EndEvent, self._capture)
        self.renderer.AddObserver(vtkCommand.StartEvent, self._restore)

    # ------------------------------------------------------------------ actors
    def add_points(self, points, colors=None, color=(255, 255, 255), point_size: float = 9.0):
        """Add round points: (m, 3) float ``points`` coloured by (m, 3) uint8 ``colors`` (or one
        ``color``); returns the actor (pass it to :meth:`remove`)."""
        import numpy as np

        import pyvista as pv

        data = pv.PolyData(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        mapper = pv.DataSetMapper(data)
        if colors is not None:
            data.point_data["rgb"] = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
            mapper.SetScalarModeToUsePointFieldData()
            mapper.SelectColorArray("rgb")
            mapper.SetColorModeToDirectScalars()
            mapper.ScalarVisibilityOn()
        else:
            mapper.ScalarVisibilityOff()
        actor = pv.Actor(mapper=mapper)
        actor.SetPickable(False)
        prop = actor.prop
        prop.style = "points"
        prop.point_size = point_size
        prop.render_points_as_spheres = True
        prop.color = tuple(c / 255.0 for c in color)
        self.renderer.AddActor(actor)
        self.renderer.SetActiveCamera(self.plotter.renderer.GetActiveCamera())
        return actor

    def remove(self, actor) -> None:
        # the copy stays valid while the overlay is empty (frames are then not copied): its
        # signature still tells whether the scene changed since
        if actor is not None:
            self.renderer.RemoveActor(actor)

    @property
    def active(self) -> bool:
        return self.renderer.GetViewProps().GetNumberOfItems() > 0

    # ------------------------------------------------------------------ frames
    def _scene_signature(self) -> tuple:
        renderer = self.plotter.renderer
        camera = renderer.GetActiveCamera()
        # not the renderer's own modification time: adding and removing props bumps it (they are
        # listed below), what else it draws from is its background
        parts = [tuple(self.plotter.render_window.GetSize()), id(camera), camera.GetMTime(),
                 renderer.GetBackground(), renderer.GetBackground2(), renderer.GetGradientBackground(),
                 renderer.GetBackgroundAlpha()]
        lights = renderer.GetLights()
        lights.InitTraversal()
        for _ in range(lights.GetNumberOfItems()):
            light = lights.GetNextItem()
            parts.append((id(light), light.GetMTime()))
        props = renderer.GetViewProps()
        props.InitTraversal()
        for _ in range(props.GetNumberOfItems()):
            prop = props.GetNextProp()
            parts.append((id(prop), prop.GetMTime(), prop.GetVisibility()))
            mapper = prop.GetMapper() if hasattr(prop, "GetMapper") else None
            if mapper is not None:
                data = mapper.GetInputDataObject(0, 0)
                parts.append((mapper.GetMTime(), data.GetMTime() if data is not None else 0))
            if hasattr(prop, "GetProperty"):
                parts.append(prop.GetProperty().GetMTime())
        return tuple(parts)

    def _capture(self, *_args) -> None:
        """After the scene's renderer drew (before the overlay): copy its colour and depth."""
        if self._restoring or not self.active:
            return
        window = self.plotter.render_window
        width, height = window.GetSize()
        if width < 1 or height < 1:
            self._signature = None
            return
        window.GetRGBACharPixelData(0, 0, width - 1, height - 1, 0, self._colour, 0)
        window.GetZbufferData(0, 0, width - 1, height - 1, self._depth)
        self._signature = self._scene_signature()

    def _restore(self, *_args) -> None:
        """Before the overlay draws in an overlay-only render: put the copied scene back."""
        if not self._restoring:
            return
        window = self.plotter.render_window
        width, height = window.GetSize()
        window.SetRGBACharPixelData(0, 0, width - 1, height - 1, self._colour, 0, 0, 0)
        window.SetZbufferData(0, 0, width - 1, height - 1, self._depth)

    def render(self) -> None:
        """Show the current state: the overlay alone over the copied scene when the scene has not
        changed since it was copied, else a full render."""
        plotter = self.plotter
        if getattr(plotter, "_closed", False):
            return
        if self._signature is None or not self.active or self._signature != self._scene_signature():
            plotter.render()
            return
        self.renderer.SetActiveCamera(plotter.renderer.GetActiveCamera())
        plotter.renderer.SetDraw(False)
        self._restoring = True
        try:
            plotter.render()
            self.fast_renders += 1
        finally:
            self._restoring = False
            plotter.renderer.SetDraw(True)
        self._signature = self._scene_signature()  # only the Draw switch touched the scene
