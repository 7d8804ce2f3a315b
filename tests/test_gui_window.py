"""The main window under Xvfb (pytest-xvfb), driven through its real code paths."""

from __future__ import annotations

import numpy as np
import pytest
from PySide6.QtCore import QMimeData, QPoint, QPointF, Qt, QThreadPool, QTimer, QUrl
from PySide6.QtGui import QDragEnterEvent, QDropEvent, QImage
from PySide6.QtWidgets import QApplication, QMessageBox

from faceapp.gui import main_window as main_window_module
from faceapp.gui.main_window import STEPS, MainWindow
from gui_helpers import DialogAnswer

pytestmark = pytest.mark.gui


@pytest.fixture
def window(qtbot, tmp_path):
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    qtbot.addWidget(win)
    win.show()
    qtbot.waitExposed(win)
    yield win
    win.project.mark_saved()    # a test that failed midway leaves no question to hang the run on
    win.close()
    # the window's background workers (target description) finish before the next test
    assert QThreadPool.globalInstance().waitForDone(120000)


def viewport_image(win) -> np.ndarray:
    """(h, w, 3) uint8: what the viewport shows now."""
    win.viewport.render()
    return np.asarray(win.viewport.screenshot(return_img=True))[..., :3]


def window_image(win) -> np.ndarray:
    """(h, w, 3) uint8: the whole window grabbed by Qt (menus, docks and the viewport)."""
    image = win.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
    rows = np.frombuffer(image.constBits(), np.uint8).reshape(image.height(), image.bytesPerLine())
    return rows[:, :image.width() * 3].reshape(image.height(), image.width(), 3).copy()


def foreground_fraction(image: np.ndarray) -> float:
    """Fraction of pixels that differ from the background (a vertical gradient: each row's
    background is the colour at its left edge)."""
    background = image[:, :1, :].astype(int)
    return float((np.abs(image.astype(int) - background).max(axis=2) > 24).mean())


def distinct_colours(image: np.ndarray) -> int:
    return len(np.unique(image.reshape(-1, 3), axis=0))


def test_window_shows_the_template_face(window):
    mesh = window.template_mesh
    assert mesh is not None and mesh.n_vertices > 1000
    assert window.viewport.actors.get("template") is not None
    image = viewport_image(window)
    assert distinct_colours(image) > 200, "the viewport looks blank"
    assert 0.05 < foreground_fraction(image) < 0.9, "the face is missing or fills everything"
    whole = window_image(window)
    assert whole.shape[0] >= window.height() * 0.9 and distinct_colours(whole) > 200
    assert not window.windowIcon().isNull()
    assert window.statusBar().isVisible() and "template" in window.mesh_label.text()


def test_menus_and_steps(window):
    titles = [action.text() for action in window.menuBar().actions()]
    assert titles == ["&File", "&Edit", "&View", "F&it", "&Animation", "&Help"]
    assert window.reset_camera_action.shortcut().toString() == "F"
    shortcuts = {a.shortcut().toString() for a in (window.open_action, window.save_action, window.undo_action,
                                                    window.redo_action, window.play_action, window.next_frame_action,
                                                    window.previous_frame_action)}
    assert shortcuts == {"Ctrl+O", "Ctrl+S", "Ctrl+Z", "Ctrl+Shift+Z", "Space", "Right", "Left"}
    # every action with a shortcut is in a menu too
    in_menus = set()
    for menu_action in window.menuBar().actions():
        stack = [menu_action.menu()]
        while stack:
            menu = stack.pop()
            for action in menu.actions():
                in_menus.add(action)
                if action.menu() is not None:
                    stack.append(action.menu())
    assert all(action in in_menus for action in window.actions() if not action.shortcut().isEmpty())
    items = [window.step_list.item(i) for i in range(window.step_list.count())]
    assert [item.text().split()[-1] for item in items] == [s.label.split()[-1] for s in STEPS]
    assert all(item.flags() & Qt.ItemFlag.ItemIsEnabled for item in items)
    # without a target every later step says why it cannot run yet
    assert items[0].toolTip() == ""
    assert all(item.toolTip() == "Open a target first." for item in items[1:])


def test_file_open_shows_a_shared_target(window, qtbot, monkeypatch, target_file):
    path = target_file("old-man-max")
    before = viewport_image(window)
    # Only the dialog is replaced; File > Open runs its real path from there.
    monkeypatch.setattr(main_window_module.QFileDialog, "getOpenFileName",
                        staticmethod(lambda *args, **kwargs: (str(path), "")))
    window.open_action.trigger()
    assert window.target is not None and window.target.path == path
    assert window.target.mesh.n_vertices == 5272 and window.target.mesh.n_faces == 10540
    assert window.viewport.actors.get("target") is not None
    assert window.viewport.actors.get("template") is None
    assert window.target_polydata.n_points == 5272
    assert window.target_labels["vertices"].text() == "5,272"
    assert window.target_labels["kind"].text() == "triangles"
    after = viewport_image(window)
    assert distinct_colours(after) > 200 and foreground_fraction(after) > 0.05
    assert np.abs(after.astype(int) - before.astype(int)).max(axis=2).mean() > 5, "the view did not change"
    assert window.recent_files()[0] == str(path.resolve())
    assert path.name in window.windowTitle()

    # View > Show template swaps the shown mesh, and back
    window.show_template_action.setChecked(True)
    assert window.viewport.actors.get("template") is not None and "target" not in window.viewport.actors
    window.show_template_action.setChecked(False)
    assert window.viewport.actors.get("target") is not None and "template" not in window.viewport.actors


def test_a_point_cloud_is_drawn(window, make_file):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(2000, 3)) * [1.0, 1.4, 0.6]
    path = make_file("cloud.obj", "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in points))
    assert window.open_file(path)
    assert window.target.mesh.is_points
    assert window.target_labels["kind"].text() == "points"
    assert foreground_fraction(viewport_image(window)) > 0.01


@pytest.mark.parametrize("name, content, reason", [
    ("broken.obj", "v 1 2\nf 1 2 3\n", "line 1"),
    ("missing.obj", None, "no such file"),
    ("mesh.xyz", "1 2 3\n", "format"),
    ("empty.obj", "", "empty"),
    ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "nan"),
])
def test_a_bad_file_shows_the_reason_and_the_window_stays_up(window, qtbot, make_file, tmp_path,
                                                             target_file, name, content, reason):
    good = target_file("suzanne")
    assert window.open_file(good)
    path = make_file(name, content) if content is not None else tmp_path / name
    closer = DialogAnswer()
    try:
        assert window.open_file(path) is False
    finally:
        closer.stop()
    assert len(closer.texts) == 1
    text = closer.texts[0]
    assert name in text and reason in text.lower() and "\n" not in text
    assert window.isVisible()
    assert window.target.path == good, "a failed open must keep the previous target"
    assert window.viewport.actors.get("target") is not None


def test_dropping_a_file_opens_it(window, qtbot, target_file):
    path = target_file("mediapipe-canonical")
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(str(path))])
    centre = QPointF(window.width() / 2, window.height() / 2)
    # Qt delivers a drop only to the widget that accepted the drag entering it.
    enter = QDragEnterEvent(centre, Qt.DropAction.CopyAction, mime,
                            Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier)
    QApplication.sendEvent(window, enter)
    assert enter.isAccepted()
    drop = QDropEvent(centre, Qt.DropAction.CopyAction, mime, Qt.MouseButton.LeftButton,
                      Qt.KeyboardModifier.NoModifier)
    QApplication.sendEvent(window, drop)
    qtbot.waitUntil(lambda: window.target is not None, timeout=10000)
    assert window.target.path == path and window.target.mesh.n_vertices == 468


def test_recent_files_reopen(window, qtbot, target_file):
    path = target_file("suzanne")
    assert window.open_file(path)
    window.target = None
    actions = window.recent_menu.actions()
    assert actions and actions[0].text() == path.name
    actions[0].trigger()
    assert window.target is not None and window.target.path.resolve() == path.resolve()


def test_close_closes_the_plotter(qtbot):
    win = MainWindow()
    qtbot.addWidget(win)
    win.show()
    qtbot.waitExposed(win)
    win.close()
    assert win.viewport._closed


def test_faceapp_gui_file_opens_the_window(qapp, target_file):
    """``faceapp gui FILE`` through the CLI: the window comes up with FILE loaded."""
    from faceapp.cli.main import main

    path = target_file("suzanne")
    seen = {"polls": 0}

    def check_and_close():
        seen["polls"] += 1
        windows = [w for w in QApplication.topLevelWidgets() if isinstance(w, MainWindow) and w.isVisible()]
        if windows and windows[0].target is not None:
            seen["vertices"] = windows[0].target.mesh.n_vertices
            windows[0].close()
        elif seen["polls"] > 400:  # 20 s: give up, but do not hang the suite
            for w in windows:
                w.close()

    poll = QTimer()
    poll.setInterval(50)
    poll.timeout.connect(check_and_close)
    poll.start()
    try:
        assert main(["gui", str(path)]) == 0
    finally:
        poll.stop()
    assert seen.get("vertices") == 507


def test_without_template_resources_the_window_says_so_and_still_opens_files(qtbot, monkeypatch,
                                                                               tmp_path, target_file):
    monkeypatch.setenv("FACEAPP_RESOURCES", str(tmp_path))
    main_window_module.clear_template_cache()
    try:
        win = MainWindow()
        qtbot.addWidget(win)
        win.show()
        qtbot.waitExposed(win)
        assert win.template is None
        assert win.viewport.actors.get("hint") is not None
        assert win.open_file(target_file("suzanne"))
        assert "hint" not in win.viewport.actors
        win.close()
    finally:
        main_window_module.clear_template_cache()


def test_keys_in_the_viewport_are_the_windows(window, qtbot):
    """F and W are the window's actions; VTK's and pyvista's one-letter keys are off."""
    with qtbot.waitActive(window):
        window.activateWindow()
    window.viewport.setFocus()
    actor = window.viewport.actors["template"]
    camera = window.viewport.camera
    for key in (Qt.Key.Key_3, Qt.Key.Key_E, Qt.Key.Key_Q, Qt.Key.Key_S, Qt.Key.Key_P, Qt.Key.Key_Up):
        qtbot.keyClick(window.viewport, key)
    assert not window.viewport.render_window.GetStereoRender()
    assert not window.viewport._closed and window.isVisible()
    assert actor.prop.style.lower() == "surface"

    qtbot.keyClick(window.viewport, Qt.Key.Key_W)
    assert window.wireframe_action.isChecked() and actor.prop.style.lower() == "wireframe"
    qtbot.keyClick(window.viewport, Qt.Key.Key_W)
    assert actor.prop.style.lower() == "surface"

    camera.zoom(3.0)
    zoomed = camera.position
    qtbot.keyClick(window.viewport, Qt.Key.Key_F)
    assert np.linalg.norm(np.subtract(camera.position, zoomed)) > 0, "F did not reset the camera"


def test_the_target_is_framed_from_the_front_once_its_orientation_is_known(window, qtbot, target_file):
    """old-man-max faces -Z with +Y up: after the background estimate, the camera looks at
    its face (from the -Z side) with +Y up; the window stays responsive meanwhile."""
    assert window.open_file(target_file("old-man-max"))
    assert window.target_axes is None and window.busy_bar.isVisible()
    qtbot.waitUntil(lambda: window.target_axes is not None, timeout=60000)
    assert window.target_axes == ("+Y", "-Z")
    assert window.target_labels["facing"].text() == "-Z, up +Y"
    assert window.target_labels["parts"].text() == "1" and window.target_labels["holes"].text() == "0"
    qtbot.waitUntil(lambda: not window.busy_bar.isVisible(), timeout=5000)
    camera = window.viewport.camera
    direction = np.subtract(camera.position, camera.focal_point)
    direction /= np.linalg.norm(direction)
    assert direction @ [0.0, 0.0, -1.0] > 0.99
    assert np.asarray(camera.up) @ [0.0, 1.0, 0.0] > 0.99
    # F keeps that view
    camera.azimuth = 60
    window.reset_camera()
    direction = np.subtract(camera.position, camera.focal_point)
    assert direction @ [0.0, 0.0, -1.0] / np.linalg.norm(direction) > 0.99


def test_the_viewport_is_interactive_even_after_off_screen_rendering(qtbot, monkeypatch):
    """Off-screen renderers (exports, landmark proposal) may set pyvista.OFF_SCREEN globally;
    the window's viewport must still be a live, interactive view."""
    import pyvista

    monkeypatch.setattr(pyvista, "OFF_SCREEN", True)
    win = MainWindow()
    qtbot.addWidget(win)
    win.show()
    qtbot.waitExposed(win)
    assert win.viewport.iren is not None
    assert foreground_fraction(viewport_image(win)) > 0.05
    win.close()


def test_the_fit_parameters_choose_the_head_or_the_face_mask(window, qtbot):
    """The fit panel's head check box is the registration's coarse extent, both ways; its holes
    check box is whether openings are matched onto the target's holes; its expression box whether
    a face that is not neutral is fitted from the template posed like it."""
    panel = window.fit_panel
    assert window.project.options.coarse_extent == "head" and panel.head_check.isChecked()
    qtbot.mouseClick(panel.head_check, Qt.MouseButton.LeftButton)
    assert window.project.options.coarse_extent == "face" and not panel.head_check.isChecked()
    qtbot.mouseClick(panel.head_check, Qt.MouseButton.LeftButton)
    assert window.project.options.coarse_extent == "head"
    assert window.project.options.match_openings and panel.holes_check.isChecked()
    # on its box (the widget spans the form's width, its middle can be past the label)
    qtbot.mouseClick(panel.holes_check, Qt.MouseButton.LeftButton, pos=QPoint(8, panel.holes_check.height() // 2))
    assert not window.project.options.match_openings and not panel.holes_check.isChecked()
    # the expression box: a face that is not neutral fitted from the template posed like it
    assert window.project.options.expression_rest and panel.expression_check.isChecked()
    qtbot.mouseClick(panel.expression_check, Qt.MouseButton.LeftButton,
                     pos=QPoint(8, panel.expression_check.height() // 2))
    assert not window.project.options.expression_rest and not panel.expression_check.isChecked()
    panel.reset_options()
    assert window.project.options.match_openings and panel.holes_check.isChecked()
    assert window.project.options.expression_rest and panel.expression_check.isChecked()
    assert window.project.dirty                         # an options change is a change to save
    with DialogAnswer(QMessageBox.StandardButton.Discard) as answers:
        window.close()
    assert answers.texts and "unsaved changes" in answers.texts[0]


def test_every_numeric_fit_parameter_edits_its_option_and_resets(window, qtbot):
    """Each number field of the fit panel (typed in, as a user does) becomes the option of its
    name; "Reset to defaults" brings every one back."""
    from faceapp.core.nonrigid import RegistrationOptions
    from faceapp.gui.fit_panel import NUMBER_FIELDS

    panel = window.fit_panel
    defaults = RegistrationOptions()
    for name, _label, low, high, _step, decimals, _tip in NUMBER_FIELDS:
        box = panel.numbers[name]
        assert box.value() == pytest.approx(getattr(defaults, name))
        wanted = high if decimals == 0 else round(low + 0.75 * (high - low), decimals)
        box.selectAll()
        qtbot.keyClicks(box, f"{wanted:.{decimals}f}" if decimals else str(int(wanted)))
        box.editingFinished.emit()
        assert getattr(window.project.options, name) == pytest.approx(wanted), name
    panel.reset_options()
    for name, *_ in NUMBER_FIELDS:
        assert getattr(window.project.options, name) == pytest.approx(getattr(defaults, name))
        assert panel.numbers[name].value() == pytest.approx(getattr(defaults, name))
    with DialogAnswer(QMessageBox.StandardButton.Discard):
        window.close()


def test_a_glb_with_texture_seams_reads_as_one_part(window, qtbot, tmp_path):
    """A glTF binary that repeats its vertices along seams: the Target panel counts the
    surface's one part, and says how many repeated vertices it joined."""
    import trimesh

    from transfer_cases import ict_head_part, quadrant_islands, with_seams

    face = ict_head_part()
    seamed, original = with_seams(face, quadrant_islands(face, face.vertices.mean(axis=0)))
    path = tmp_path / "seamed.glb"
    trimesh.Trimesh(seamed.vertices, seamed.triangles, process=False).export(path)
    assert window.open_file(path)
    assert window.target.mesh.n_vertices == seamed.n_vertices and window.target.mesh.n_components > 1
    qtbot.waitUntil(lambda: window.target_labels["parts"].text() not in ("...", ""), timeout=60000)
    assert window.target_labels["parts"].text() == "1"
    repeated = seamed.n_vertices - face.n_vertices
    assert f"{repeated} vertices the file repeats" in window.target_labels["parts"].toolTip()
