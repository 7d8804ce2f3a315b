"""The landmark layer over the viewport (faceapp.gui.overlay): a landmark change redraws only the
markers over a copy of the scene, and the picture is the one a full render draws; any other change
(camera, target vertices) renders everything."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QPoint, Qt
from PySide6.QtTest import QTest

from faceapp.gui.main_window import MainWindow
from faceapp.gui.picking import world_to_widget

pytestmark = pytest.mark.gui
LANDMARKS = Path(__file__).parent / "data" / "landmarks"


def framebuffer(win) -> np.ndarray:
    """(h, w, 4) uint8 what the viewport's last render drew (its render framebuffer)."""
    from vtkmodules.vtkCommonCore import vtkUnsignedCharArray
    from vtkmodules.util.numpy_support import vtk_to_numpy

    window = win.viewport.render_window
    width, height = window.GetSize()
    pixels = vtkUnsignedCharArray()
    window.GetRGBACharPixelData(0, 0, width - 1, height - 1, 0, pixels, 0)
    return vtk_to_numpy(pixels).reshape(height, width, 4).copy()


def full_render(win) -> np.ndarray:
    win.viewport.render()  # the plotter itself: always the whole scene
    return framebuffer(win)


def assert_same_picture(a: np.ndarray, b: np.ndarray) -> None:
    differs = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 2
    assert differs.mean() < 1e-4, f"{differs.sum()} pixels differ from a full render"


@pytest.fixture
def window(qtbot, tmp_path, target_file):
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    qtbot.addWidget(win, before_close_func=lambda w: w.project.mark_saved())
    win.resize(1100, 760)
    win.show()
    qtbot.waitExposed(win)
    assert win.open_file(target_file("walt-head"))
    deadline = 600
    while win.target_axes is None and deadline:
        QTest.qWait(50)
        deadline -= 1
    win.select_step("landmarks")
    win.viewport.camera.zoom(1.5)
    win.viewport.render()
    return win


def click(win, point) -> None:
    xy = world_to_widget(win.viewport, np.asarray(point)[None])[0]
    QTest.mouseClick(win.viewport, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                     QPoint(int(round(xy[0])), int(round(xy[1]))))
    QTest.qWait(30)  # the panel's deferred refresh


@pytest.mark.slow
def test_a_click_redraws_only_the_landmarks_and_shows_what_a_full_render_shows(window):
    win = window
    truth = {e["name"]: np.array(e["position"]) for e in
             json.loads((LANDMARKS / "walt-head.json").read_text())["landmarks"]}
    overlay = win.scene.overlay
    names = win.project.landmarks.names[:5]
    before = overlay.fast_renders
    for name in names:
        click(win, truth[name])
        assert win.project.landmarks.position(name) is not None
    assert overlay.fast_renders - before >= len(names) - 1  # the first click may copy the scene first
    shown = framebuffer(win)
    assert_same_picture(shown, full_render(win))
    # the markers are drawn: the picture differs from the scene without them
    markers = win.scene.landmark_actor
    markers.SetVisibility(False)
    without = full_render(win)
    markers.SetVisibility(True)
    assert (np.abs(shown.astype(int) - without.astype(int)).max(axis=2) > 40).sum() > 20

    # a camera change is not a landmark change: the whole scene is drawn
    win.viewport.camera.Azimuth(25)
    fast = overlay.fast_renders
    win.scene.render()
    assert overlay.fast_renders == fast
    turned = framebuffer(win)
    assert_same_picture(turned, full_render(win))
    assert (np.abs(turned.astype(int) - shown.astype(int)).max(axis=2) > 40).mean() > 0.01

    # new target vertices with a landmark change in the same event: the whole scene too
    vertices = win.target.mesh.vertices.copy()
    vertices[:, 1] += 0.03 * np.ptp(vertices[:, 1])
    win.scene.set_target_vertices(vertices, render=False)
    win.project.landmarks.select(names[0])
    win.draw_landmarks(render=False)
    win.scene.render()
    assert overlay.fast_renders == fast
    assert_same_picture(framebuffer(win), full_render(win))
    # then a landmark change alone: fast again, still the true picture
    win.project.landmarks.select(names[1])
    win.draw_landmarks(render=False)
    win.scene.render()
    assert overlay.fast_renders == fast + 1
    assert_same_picture(framebuffer(win), full_render(win))
