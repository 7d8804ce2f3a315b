"""Picking points on the target in the viewport, and mapping 3D points to widget pixels.

Surfaces are picked with VTK's ``vtkCellPicker`` restricted to the target actor, with a
``vtkStaticCellLocator`` so a pick on a 100k-triangle mesh costs about a millisecond instead of
a pass over every cell. Point clouds have no surface to hit: the pick is the front-most point
within a few pixels of the cursor.

Widget coordinates are Qt's (logical pixels, origin top-left); VTK's display coordinates are
device pixels with the origin bottom-left. :func:`world_to_widget` and :func:`widget_to_display`
convert exactly as ``pyvistaqt`` does for mouse events, so a click sent to the widget at
``world_to_widget(p)`` reaches VTK at the display pixel of ``p``.
"""

from __future__ import annotations

import numpy as np

import faceapp.gui  # noqa: F401
from vtkmodules.vtkCommonDataModel import vtkStaticCellLocator
from vtkmodules.vtkRenderingCore import vtkCellPicker

#: point clouds: a click takes the front-most point within this many pixels
POINT_PICK_PIXELS = 6.0


def widget_to_display(plotter, x: float, y: float) -> tuple[int, int]:
    """VTK display pixel of the widget position (x, y) (as pyvistaqt maps mouse events)."""
    scale = plotter.devicePixelRatioF()
    return round(x * scale), round((plotter.height() - y - 1) * scale)


def world_to_display(plotter, points) -> np.ndarray:
    """(m, 3) world points -> (m, 3) VTK display (x, y, depth in [0, 1]) of the plotter's renderer."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    renderer = plotter.renderer
    width, height = renderer.GetSize()
    if width == 0 or height == 0:
        return np.full((len(points), 3), np.nan)
    camera = renderer.GetActiveCamera()
    aspect = renderer.GetTiledAspectRatio()
    matrix = camera.GetCompositeProjectionTransformMatrix(aspect, -1.0, 1.0)
    m = np.array([[matrix.GetElement(i, j) for j in range(4)] for i in range(4)])
    homogeneous = np.c_[points, np.ones(len(points))] @ m.T
    ndc = homogeneous[:, :3] / homogeneous[:, 3:4]
    x0, y0 = renderer.GetOrigin()
    display = np.empty((len(points), 3))
    display[:, 0] = x0 + (ndc[:, 0] + 1.0) * 0.5 * width
    display[:, 1] = y0 + (ndc[:, 1] + 1.0) * 0.5 * height
    display[:, 2] = (ndc[:, 2] + 1.0) * 0.5
    return display


def world_to_widget(plotter, points) -> np.ndarray:
    """(m, 3) world points -> (m, 2) float widget positions (Qt logical pixels, origin top-left)."""
    display = world_to_display(plotter, points)
    scale = plotter.devicePixelRatioF()
    out = np.empty((len(display), 2))
    out[:, 0] = display[:, 0] / scale
    out[:, 1] = plotter.height() - 1 - display[:, 1] / scale
    return out


class SurfacePicker:
    """Picks the target under a widget position: ``pick(x, y) -> (3,) point or None``.

    scene : the :class:`faceapp.gui.scene.Scene` whose target actor (re-created when a colour
            map changes) and points are picked
    """

    def __init__(self, plotter, scene):
        self.plotter = plotter
        self.scene = scene
        self._picker = vtkCellPicker()
        self._picker.SetTolerance(1e-6)
        self._picker.PickFromListOn()
        self._locator = None
        self._actor = None

    def _prepare(self):
        """Point the VTK picker at the scene's current target actor (with a cell locator built on
        the dataset the actor draws, available after the first render)."""
        actor = self.scene.target_actor
        if actor is not self._actor:
            self._actor = actor
            self._picker.InitializePickList()
            self._picker.RemoveAllLocators()
            self._locator = None
            if actor is not None:
                self._picker.AddPickList(actor)
        if self._locator is None and actor is not None:
            dataset = actor.GetMapper().GetInput()
            if dataset is not None and dataset.GetNumberOfCells() > 0:
                locator = vtkStaticCellLocator()
                locator.SetDataSet(dataset)
                locator.BuildLocator()
                self._picker.AddLocator(locator)
                self._locator = locator
        return actor

    def pick(self, x: float, y: float) -> np.ndarray | None:
        """(3,) float world point of the target under widget position (x, y), or None (missed)."""
        target = self.scene.target
        if target is None:
            return None
        if target.is_points:
            return self._pick_point(np.asarray(self.scene.target_polydata.points, dtype=np.float64), x, y)
        actor = self._prepare()
        if actor is None:
            return None
        dx, dy = widget_to_display(self.plotter, x, y)
        if not self._picker.Pick(dx, dy, 0.0, self.plotter.renderer):
            return None
        if self._picker.GetActor() is not actor:
            return None
        return np.array(self._picker.GetPickPosition(), dtype=np.float64)

    def _pick_point(self, points: np.ndarray, x: float, y: float) -> np.ndarray | None:
        display = world_to_display(self.plotter, points)
        dx, dy = widget_to_display(self.plotter, x, y)
        scale = self.plotter.devicePixelRatioF()
        near = np.hypot(display[:, 0] - dx, display[:, 1] - dy) <= POINT_PICK_PIXELS * scale
        near &= (display[:, 2] >= 0) & (display[:, 2] <= 1)
        if not near.any():
            return None
        candidates = np.flatnonzero(near)
        return points[candidates[np.argmin(display[candidates, 2])]].copy()
