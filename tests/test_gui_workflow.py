"""The whole job in the real window (pytest-qt under Xvfb): landmarks by clicking, fit, maps,
AU preview, timeline, curve editing, export, project files, autosave recovery, error dialogs.

Clicks are real mouse events sent to the viewport widget at the screen position of known 3D
points (the hand-checked landmark files of tests/data/landmarks projected through the
renderer's camera), so placement goes through the same VTK picking path as a user's click.
Screenshots of the main states go to a temporary folder (``FACEAPP_GUI_SHOTS`` to keep them)
and are checked to show something.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QPoint, QPointF, Qt, QTimer
from PySide6.QtGui import QImage
from PySide6.QtWidgets import QMessageBox
from PySide6.QtTest import QTest

from faceapp.gui.main_window import MainWindow
from gui_helpers import DialogAnswer
from faceapp.gui.picking import world_to_widget

pytestmark = pytest.mark.gui
LANDMARKS = Path(__file__).parent / "data" / "landmarks"


# ---------------------------------------------------------------------------------- helpers
def wait_until(predicate, timeout: float = 120.0) -> None:
    """Wait in a real event loop (qWait polling would starve the window's workers)."""
    from faceapp.gui.workers import wait_until as wait_in_event_loop

    if not wait_in_event_loop(predicate, timeout):
        raise AssertionError(f"timed out after {timeout:.0f} s")


def grab(widget) -> np.ndarray:
    image = widget.grab().toImage().convertToFormat(QImage.Format.Format_RGB888)
    rows = np.frombuffer(image.constBits(), np.uint8).reshape(image.height(), image.bytesPerLine())
    return rows[:, :image.width() * 3].reshape(image.height(), image.width(), 3).copy()


def viewport_image(win) -> np.ndarray:
    win.viewport.render()
    return np.asarray(win.viewport.screenshot(return_img=True))[..., :3]


def shot(win, name: str, folder: Path) -> np.ndarray:
    """Save a screenshot of the window and check it is not blank."""
    image = grab(win)
    folder.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    Image.fromarray(image).save(folder / f"gui-{name}.png")
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 300, f"screenshot {name} looks blank"
    viewport = viewport_image(win)
    background = viewport[:, :1, :].astype(int)
    assert (np.abs(viewport.astype(int) - background).max(axis=2) > 24).mean() > 0.03, f"{name}: empty viewport"
    return image


@pytest.fixture
def shots(tmp_path) -> Path:
    keep = os.environ.get("FACEAPP_GUI_SHOTS")
    return Path(keep) if keep else tmp_path / "shots"


def new_window(qtbot, tmp_path) -> MainWindow:
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    # a failed test must not leave a dirty window whose close would wait for an answer
    qtbot.addWidget(win, before_close_func=lambda w: w.project.mark_saved())
    win.resize(1380, 860)
    win.show()
    qtbot.waitExposed(win)
    return win


def close_window(win) -> None:
    from PySide6.QtCore import QThreadPool

    win.project.mark_saved()  # nothing to ask about
    win.close()
    assert QThreadPool.globalInstance().waitForDone(180000)


def hand_checked(name: str) -> dict[str, np.ndarray]:
    document = json.loads((LANDMARKS / f"{name}.json").read_text())
    return {entry["name"]: np.array(entry["position"], dtype=float) for entry in document["landmarks"]}


def click_at(win, point) -> QPoint:
    xy = world_to_widget(win.viewport, np.asarray(point)[None])[0]
    position = QPoint(int(round(xy[0])), int(round(xy[1])))
    QTest.mouseClick(win.viewport, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, position)
    return position


def face_size(points: dict) -> float:
    array = np.array(list(points.values()))
    return float(np.linalg.norm(array.max(axis=0) - array.min(axis=0)))


# ---------------------------------------------------------------------------------- landmarking
@pytest.mark.slow
def test_place_all_landmarks_by_clicking_then_undo_redo_drag_save_reload(qtbot, tmp_path, target_file, shots):
    win = new_window(qtbot, tmp_path)
    try:
        path = target_file("nefertiti")
        assert win.open_file(path)
        wait_until(lambda: win.target_axes is not None)  # framed from the front
        win.select_step("landmarks")
        assert win.landmarking.active
        truth = hand_checked("nefertiti")
        size = face_size(truth)
        editor = win.project.landmarks
        assert win.step_blocker("fit") == "44 landmarks missing: " + ", ".join(editor.names[:4]) + " ..."
        camera = win.viewport.camera
        camera.zoom(1.8)  # the face fills the view: one pixel is ~0.2% of the face size
        errors, answers = {}, []
        for name in editor.names:
            assert editor.current == name, "the next landmark is selected after each click"
            click_at(win, truth[name])
            placed = editor.position(name)
            assert placed is not None, f"{name} was not placed"
            errors[name] = float(np.linalg.norm(placed - truth[name])) / size
            answers.append(win.landmarking.last_click_seconds)
        worst = max(errors, key=errors.get)
        assert errors[worst] < 0.015, f"{worst} landed {100 * errors[worst]:.2f}% of the face size away"
        assert np.median(list(errors.values())) < 0.004
        assert editor.complete and editor.current is None
        assert win.scene.landmark_actor.GetMapper().GetInput().GetNumberOfPoints() == 44
        assert win.step_blocker("fit") is None and win.fit_panel.run_button.isEnabled()
        print(f"\nclick -> landmark drawn: median {1000 * np.median(answers):.1f} ms, max {1000 * max(answers):.1f} ms")
        shot(win, "landmarks", shots)

        # Ctrl+Z / Ctrl+Shift+Z through the window's shortcuts
        chin = editor.position("chin")
        with qtbot.waitActive(win):
            win.activateWindow()
        qtbot.keyClick(win.viewport, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
        assert editor.position("chin") is None and editor.current == "chin"
        assert win.step_blocker("fit").startswith("1 landmark missing: chin")
        qtbot.keyClick(win.viewport, Qt.Key.Key_Z,
                       Qt.KeyboardModifier.ControlModifier | Qt.KeyboardModifier.ShiftModifier)
        np.testing.assert_array_equal(editor.position("chin"), chin)

        # drag a placed landmark along the surface: press on it, move, release
        start = editor.position("nose_tip")
        goal = truth["lip_upper_mid"] * 0.5 + truth["nose_tip"] * 0.5  # between nose and lip (on the face)
        a = world_to_widget(win.viewport, start[None])[0]
        b = world_to_widget(win.viewport, goal[None])[0]
        QTest.mousePress(win.viewport, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                         QPoint(int(round(a[0])), int(round(a[1]))))
        camera_before = np.array(camera.position)
        for f in np.linspace(0.2, 1.0, 5):
            xy = a + f * (b - a)
            QTest.mouseMove(win.viewport, QPoint(int(round(xy[0])), int(round(xy[1]))))
        QTest.mouseRelease(win.viewport, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                           QPoint(int(round(b[0])), int(round(b[1]))))
        moved = editor.position("nose_tip")
        assert np.linalg.norm(moved - start) > 0.02 * size, "the drag did not move the landmark"
        assert np.allclose(camera.position, camera_before), "dragging a landmark must not turn the camera"
        distance = win.surface_index().distances(moved[None])[0]
        assert distance < 1e-6 * size, "a dragged landmark stays on the surface"
        editor.undo()  # one undo step per drag
        np.testing.assert_array_equal(editor.position("nose_tip"), start)

        # mirror aid: a removed left landmark comes back from its right partner, on the surface
        editor.remove("mouth_corner_L")
        assert editor.current == "mouth_corner_L"
        win.mirror_action.trigger()
        mirrored = editor.position("mouth_corner_L")
        assert mirrored is not None
        assert np.linalg.norm(mirrored - truth["mouth_corner_L"]) < 0.05 * size
        assert win.surface_index().distances(mirrored[None])[0] < 1e-6 * size
        editor.undo()
        editor.undo()

        # Delete removes the current landmark
        editor.select("chin")
        qtbot.keyClick(win.viewport, Qt.Key.Key_Delete)
        assert editor.position("chin") is None
        editor.undo()

        # save the landmark file and the project, reload both, compare
        landmark_file = win.save_landmarks(tmp_path / "nefertiti-landmarks.json")
        saved = hand_checked_from(landmark_file)
        project_file = win.save_project(tmp_path / "work.faceapp")
        assert project_file is not None and not win.project.dirty and "work" in win.windowTitle()
        positions = {n: editor.position(n) for n in editor.names}
        for name, xyz in positions.items():
            np.testing.assert_array_equal(saved[name], xyz)
    finally:
        close_window(win)

    other = new_window(qtbot, tmp_path)
    try:
        assert other.open_file(project_file)
        assert other.target is not None and other.target.path.resolve() == path.resolve()
        for name, xyz in positions.items():
            np.testing.assert_array_equal(other.project.landmarks.position(name), xyz)
        assert not other.project.dirty
        other.project.landmarks.clear()
        assert other.load_landmarks(landmark_file)
        for name, xyz in positions.items():
            np.testing.assert_array_equal(other.project.landmarks.position(name), xyz)
    finally:
        close_window(other)


def hand_checked_from(path) -> dict[str, np.ndarray]:
    document = json.loads(Path(path).read_text())
    return {entry["name"]: np.array(entry["position"], dtype=float) for entry in document["landmarks"]}


def test_point_clouds_are_picked_by_their_nearest_point(qtbot, tmp_path, make_file):
    rng = np.random.default_rng(3)
    points = rng.normal(size=(3000, 3)) * [1.0, 1.3, 0.5]
    path = make_file("cloud.ply", "ply\nformat ascii 1.0\nelement vertex 3000\nproperty float x\n"
                     "property float y\nproperty float z\nend_header\n"
                     + "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in points))
    win = new_window(qtbot, tmp_path)
    try:
        assert win.open_file(path)
        win.select_step("landmarks")
        camera = win.viewport.camera
        front = points[np.argsort(-(points @ (np.subtract(camera.position, camera.focal_point))))[:50]]
        target = front[7]
        click_at(win, target)
        placed = win.project.landmarks.position(win.project.landmarks.names[0])
        assert placed is not None
        assert np.any(np.all(points == placed.astype(np.float32).astype(points.dtype), axis=1)) or \
            np.min(np.linalg.norm(points - placed, axis=1)) < 1e-5, "a cloud landmark is one of its points"
    finally:
        close_window(win)


@pytest.mark.slow
def test_propose_landmarks_runs_in_the_background_and_is_one_undo_step(qtbot, tmp_path, target_file):
    win = new_window(qtbot, tmp_path)
    try:
        assert win.open_file(target_file("male-head"))
        win.select_step("landmarks")
        ticks = []
        timer = QTimer()
        timer.timeout.connect(lambda: ticks.append(1))
        timer.start(25)
        with DialogAnswer() as answers:  # an error dialog must fail the test, not hang it
            win.propose_action.trigger()
            assert "propose" in win._busy and win.busy_bar.isVisible()
            wait_until(lambda: "propose" not in win._busy, timeout=300)
        timer.stop()
        assert not answers.texts, answers.texts
        editor = win.project.landmarks
        assert editor.complete, win.statusBar().currentMessage()
        assert ticks, "the window froze during the proposal"
        truth = hand_checked("male-head")
        size = face_size(truth)
        errors = [np.linalg.norm(editor.position(n) - truth[n]) / size for n in editor.names]
        assert np.median(errors) < 0.03, "the proposal is far from the hand-checked landmarks"
        confidences = [editor.confidence(n) for n in editor.names]
        assert all(c is not None and 0 <= c <= 1 for c in confidences)
        QTest.qWait(50)  # the list refreshes once the event is handled
        shown = win.landmark_panel.list.item(0).text()
        assert f"{confidences[0]:.2f}" in shown  # the list shows each proposed landmark's confidence
        editor.undo()
        assert editor.placed() == []
    finally:
        close_window(win)


@pytest.mark.slow
def test_two_fits_of_a_stylised_head_show_one_progress(qtbot, tmp_path, shared_data):
    """brucewick's head coverage is unsure, so the fit runs twice (head, then face mask): the bar
    rises once from 0 to 100 over both, and the label says which fit is running."""
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    win.show()
    QTest.qWaitForWindowExposed(win)
    try:
        assert win.open_file(next((shared_data / "targets" / "brucewick").glob("*.obj")))
        assert win.load_landmarks(LANDMARKS / "brucewick.json")
        panel = win.fit_panel
        seen = fit_watching_progress(win)
        values = [value for value, _ in seen]
        labels = [label for _, label in seen]
        first = [i for i, label in enumerate(labels) if label.startswith("fit 1 of 2 (whole head)")]
        second = [i for i, label in enumerate(labels) if label.startswith("fit 2 of 2 (face mask)")]
        assert first and second and max(first) < min(second)
        assert values[first[-1]] <= 55 and 45 <= values[second[0]] < 100, "the bar should be near half at the switch"
        assert panel.progress.value() == 100
        assert set(win.project.results.report["registration"]["head_choice"]) == {"head", "face"}
    finally:
        close_window(win)


def fit_watching_progress(win) -> list[tuple[int, str]]:
    """Run the fit from the Fit step, sampling (progress bar value, iteration label) every 20 ms
    until it ends; the bar must never go back."""
    win.select_step("fit")
    panel = win.fit_panel
    seen = []
    timer = QTimer()
    timer.setInterval(20)
    timer.timeout.connect(lambda: seen.append((panel.progress.value(), panel.iteration_label.text())))
    timer.start()
    assert panel.run()
    wait_until(lambda: not panel.running, timeout=300)
    timer.stop()
    values = [value for value, _ in seen]
    assert all(b >= a for a, b in zip(values, values[1:])), "the progress went back"
    return seen


def export_through_dialog(win, formats, folder, timeout: float = 300):
    """Export ``formats`` into ``folder`` with the Export dialog, as the user would; the dialog
    (still open) after it finished without an error."""
    dialog = win.open_export_dialog()
    dialog.set_formats(formats)
    dialog.folder_edit.setText(str(folder))
    assert dialog.start()
    wait_until(lambda: not dialog.running, timeout=timeout)
    assert dialog.error is None, dialog.error
    return dialog


def _lip_gap(win, weight: float) -> float:
    """Median distance between the cut mouth's copied vertices and the vertices they copy, with
    AU27 (jawOpen) at ``weight`` in the preview (0 at neutral: the two rims lie on each other)."""
    opened = win.opened
    n = win.target.mesh.n_vertices
    lower = opened.sides["mouth_lower"]
    copies = lower[lower >= n]                        # the lower lip's copies of the lip-line vertices
    assert len(copies) == opened.info["mouth"]["cut_vertices"]
    frame = win.animator.preview_frame({"AU27": weight})  # mouth stretch: jawOpen
    return float(np.median(np.linalg.norm(frame[copies] - frame[opened.vertex_source[copies]], axis=1)))


@pytest.mark.slow
def test_a_scans_closed_mouth_is_cut_open_in_the_expressions_step(qtbot, tmp_path, shared_data):
    """demosthenes' lips are one surface: after the fit, the Expressions panel says so; ticking
    the cut transfers again onto the target cut open along the template's lip line, so jawOpen
    opens the mouth; the fit map, the exports and a saved project follow the cut mesh. Changing
    the method transfers again with it. (walt-head's open mouth gets no closed-mouth line:
    test_au_sliders_preview_on_the_target.)"""
    from faceapp.io.meshes import load_mesh

    win = new_window(qtbot, tmp_path)
    other = None
    try:
        assert win.open_file(next((shared_data / "targets" / "demosthenes").glob("*.obj")))
        assert win.load_landmarks(LANDMARKS / "demosthenes.json")
        win.select_step("fit")
        assert win.fit_panel.run()
        wait_until(lambda: win.project.expression_deltas is not None, timeout=300)
        win.select_step("expressions")
        panel = win.expression_panel
        n = win.target.mesh.n_vertices
        assert "mouth" in win.transfer.fused_opening_names and win.expression_mesh is win.target.mesh
        text = panel.status.text()
        assert "The target's mouth is closed (one surface)" in text and "Cut closed lips" in text
        stretched = win.project.expression_deltas[win.project.expression_names.index("jawOpen")]

        panel.set_transfer(cut_openings=True)  # the user ticks the box
        assert win.project.expression_deltas is None and win.project.dirty
        wait_until(lambda: win.project.expression_deltas is not None, timeout=300)
        cut = win.expression_mesh
        assert cut.n_vertices > n and win.scene.target is cut
        assert win.project.expression_deltas.shape[1] == cut.n_vertices
        assert win.opened.info["mouth"]["cut_vertices"] > 0
        assert sum(entry["cut_vertices"] for entry in win.opened.info.values()) == cut.n_vertices - n
        assert "Cut open along the template's lines: the mouth" in panel.status.text()
        assert "mouth is closed" not in panel.status.text()
        assert "cut open" in win.mesh_label.text()
        np.testing.assert_array_equal(cut.vertices[:n], win.target.mesh.vertices)
        face_size = win.project.results.face_size
        assert _lip_gap(win, 0.0) == 0.0
        assert _lip_gap(win, 1.0) > 0.05 * face_size, "jawOpen should open the cut mouth"
        # the uncut transfer could only stretch the lips: upper and lower rim moved together
        assert float(np.median(np.linalg.norm(stretched[win.opened.copied_from], axis=1))) > 0
        panel.set_weight("AU27", 1.0)
        assert np.allclose(win.scene.target_polydata.points, win.animator.preview_frame(win.project.preview))
        # the target's fit map is drawn on the cut mesh, each copy with its original's value
        win.maps_panel.choose("fit_target", units="mesh")
        values = win.scene.map_state[1]
        assert len(values) == cut.n_vertices
        np.testing.assert_array_equal(values[n:], values[win.opened.copied_from])

        # the shapes export writes the cut mesh
        win.select_step("export")
        dialog = export_through_dialog(win, ["shapes"], tmp_path / "cut")
        assert f"have {cut.n_vertices:,} vertices, the target's {n:,} first" in dialog.mesh_note.text()
        jaw = load_mesh(tmp_path / "cut" / "shapes" / "jawOpen.ply").mesh
        assert jaw.n_vertices == cut.n_vertices
        report = json.loads((tmp_path / "cut" / "report.json").read_text())
        assert report["target"]["vertices"] == cut.n_vertices
        dialog.close()

        # a saved project opens with the cut (and transfers onto the cut mesh again)
        path = win.save_project(tmp_path / "demosthenes.faceapp")
        other = new_window(qtbot, tmp_path)
        assert other.open_file(path)
        assert other.project.transfer_settings.cut_openings
        wait_until(lambda: other.project.expression_deltas is not None, timeout=300)
        assert other.expression_mesh.n_vertices == cut.n_vertices
        assert other.expression_panel.cut_check.isChecked()

        # another method: the expressions are transferred again with it
        before = win.transfer
        win.select_step("expressions")
        panel.set_transfer(method="copy")
        wait_until(lambda: win.project.expression_deltas is not None and win.transfer is not before, timeout=300)
        assert win.transfer.method == "copy" and win.expression_mesh.n_vertices == cut.n_vertices
        # untick: back on the target itself
        panel.set_transfer(cut_openings=False)
        assert win.scene.target is win.target.mesh
        wait_until(lambda: win.project.expression_deltas is not None, timeout=300)
        assert win.project.expression_deltas.shape[1] == n and win.scene.target is win.target.mesh
    finally:
        if other is not None:
            close_window(other)
        close_window(win)


# ---------------------------------------------------------------------------------- fit and after
@pytest.fixture(scope="module")
def fitted(qapp, tmp_path_factory, shared_data):
    """A window on walt-head with its hand-checked landmarks, fitted through the real worker."""
    tmp = tmp_path_factory.mktemp("fitted")
    win = MainWindow(recovery_dir=tmp / "recovery")
    win.resize(1380, 860)
    win.show()
    QTest.qWaitForWindowExposed(win)
    target = next((shared_data / "targets" / "walt-head").glob("*.obj"))
    assert win.open_file(target)
    assert win.load_landmarks(LANDMARKS / "walt-head.json")
    win.select_step("fit")
    start = win.scene.template_points() if win.scene.template_actor is not None else None
    seen = []
    ticks = []
    timer = QTimer()
    timer.setInterval(25)
    timer.timeout.connect(lambda: ticks.append(1))
    original = win.scene.set_template_vertices

    def recording(vertices, level="dense", render=True):
        original(vertices, level, render)
        seen.append(win.scene.template_points())

    win.scene.set_template_vertices = recording
    timer.start()
    assert win.fit_panel.run()
    assert win.fit_panel.running and win.fit_panel.cancel_button.isEnabled()
    wait_until(lambda: not win.fit_panel.running, timeout=300)
    timer.stop()
    win.scene.set_template_vertices = original
    wait_until(lambda: win.project.expression_deltas is not None, timeout=300)
    info = {"start": start, "seen": seen, "ticks": len(ticks), "dir": tmp}
    yield win, info
    close_window(win)


@pytest.mark.slow
def test_fit_frames_reach_the_viewport_and_the_window_stays_responsive(fitted, shots):
    win, info = fitted
    results = win.project.results
    assert results is not None and results.report["registration"]["status"] == "ok"
    frames = info["seen"]
    assert len(frames) >= 3, "the template was not redrawn during the fit"
    distinct = {round(float(np.abs(f).sum()), 3) for f in frames}
    assert len(distinct) >= 3, "the drawn frames did not change"
    assert win.fit_panel.frames_drawn >= 3 and win.fit_panel.steps_seen >= win.fit_panel.frames_drawn
    assert info["ticks"] >= 10, "the event loop was starved during the fit"
    np.testing.assert_allclose(win.scene.template_points(), results.conformed, rtol=0, atol=1e-9)
    assert "p95" in win.fit_panel.summary.text()
    # walt-head is a game head with open eyes and mouth: the summary says the template's met them
    assert results.report["registration"]["matched_openings"] == ["mouth", "eye_L", "eye_R"]
    assert "Matched onto the target's holes: the mouth, left eye and right eye" in win.fit_panel.summary.text()
    assert win.step_blocker("expressions") is None and win.step_blocker("export") is None
    shot(win, "fit", shots)


def test_cancel_stops_the_fit_at_the_next_iteration(fitted):
    win, _ = fitted
    previous = win.project.results
    steps = []
    win.fit_panel.worker_started = True
    assert win.fit_panel.run()
    win.fit_panel.worker.yielded.connect(lambda step: steps.append(step))
    wait_until(lambda: len(steps) >= 1, timeout=120)
    win.cancel_fit_action.trigger()
    wait_until(lambda: not win.fit_panel.running, timeout=120)
    assert win.project.results is previous, "a cancelled fit must keep the last finished one"
    assert "Cancelled" in win.fit_panel.status.text()
    assert len(steps) < 20, "the fit did not stop at the next iteration"
    assert win.fit_panel.run_button.isEnabled()


@pytest.mark.slow
def test_colour_maps_switch_with_scalar_bar_units_and_range(fitted, shots):
    win, _ = fitted
    win.select_step("maps")
    panel = win.maps_panel
    images = {}
    win.project.select("AU12")
    for key in ("fit_target", "fit_template", "deviation_target", "deviation_source"):
        panel.choose(key, units="fraction")
        assert panel.values is not None, f"{key}: {panel.info.text()}"
        assert win.viewport.scalar_bars, f"{key}: no scalar bar"
        assert "% of face size" in list(win.viewport.scalar_bars.keys())[0]
        images[key] = viewport_image(win)
        assert "mean" in panel.info.text()
    shot(win, "maps", shots)
    for a in images:
        for b in images:
            if a < b:
                assert np.abs(images[a].astype(int) - images[b].astype(int)).mean() > 0.5, f"{a} looks like {b}"
    # mesh units: the same map scaled by the face size
    panel.choose("fit_target", units="fraction")
    fraction = panel.values.copy()
    panel.choose("fit_target", units="mesh")
    finite = np.isfinite(fraction)
    np.testing.assert_allclose(panel.values[finite], fraction[finite] / 100 * win.project.results.face_size)
    panel.set_range(0.0, 0.5)
    assert tuple(win.scene.target_actor.mapper.scalar_range) == (0.0, 0.5)
    panel.choose("none")
    assert not win.viewport.scalar_bars


@pytest.mark.slow
def test_au_sliders_preview_on_the_target(fitted, shots):
    win, _ = fitted
    win.select_step("expressions")
    # the panel says what the unfolding did (the report's folds_removed)
    folds = win.transfer.quality["folds_removed"]
    found = sum(entry["triangles"] for entry in folds.values())
    left = sum(entry["remaining"] for entry in folds.values())
    assert f"Opened {found - left} of {found} folds" in win.expression_panel.status.text()
    assert not win.transfer.fused_opening_names and "closed" not in win.expression_panel.status.text()
    neutral = win.target.mesh.vertices
    win.expression_panel.set_weight("AU12", 1.0)
    win.expression_panel.set_weight("AU26" if "AU26" in win.expression_panel.sliders else "AU27", 0.7)
    shown = np.asarray(win.target_polydata.points)
    index = win.project.expression_names.index("AU12")
    assert np.abs(shown - neutral).max() > 0.01 * win.project.results.face_size
    expected = neutral + win.project.expression_deltas[index] * 1.0
    other = [k for k in win.project.preview if k != "AU12"][0]
    expected = expected + win.project.expression_deltas[win.project.expression_names.index(other)] * 0.7
    np.testing.assert_allclose(shown, expected, atol=1e-4 * win.project.results.face_size)
    shot(win, "expressions", shots)
    win.expression_panel.reset()
    np.testing.assert_allclose(np.asarray(win.target_polydata.points), neutral, atol=1e-5)


@pytest.mark.slow
def test_timeline_scrub_play_and_curve_editing(fitted, qtbot, shots):
    win, _ = fitted
    win.select_step("animate")
    win.timeline_bar.clip_combo.setCurrentText("happiness")
    clip = win.project.clips["happiness"]
    neutral = win.target.mesh.vertices
    scrubber = win.timeline_bar.scrubber
    drawn_before = win.timeline_bar.throttle.calls
    for value in range(clip.frames):  # a fast drag over every frame: drawing is throttled
        scrubber.setValue(value)
    wait_until(lambda: win.timeline.frame == clip.frames - 1)
    QTest.qWait(60)
    assert win.timeline_bar.throttle.calls - drawn_before < clip.frames, "scrubbing was not throttled"
    scrubber.setValue(10)
    QTest.qWait(60)
    assert win.timeline.frame == 10 and "frame 11 / 30" in win.timeline_bar.frame_label.text()
    expected = win.animator.clip_frame(clip, 10).copy()
    np.testing.assert_allclose(np.asarray(win.target_polydata.points), expected, atol=1e-5)
    assert np.abs(expected - neutral).max() > 0
    shot(win, "animate", shots)

    # holding the scrubber (a mouse drag) draws the playback proxy: the same frame on a vertex
    # subset; the release draws the full frame
    proxy = win.animator.proxy
    assert proxy is not None and proxy.n_vertices < 0.6 * win.target.mesh.n_vertices
    full = win.animator.clip_frame(clip, 15).copy()
    scrubber.setSliderDown(True)
    scrubber.setValue(15)
    QTest.qWait(60)
    assert win.scene.proxy_shown and not win.scene.target_actor.GetVisibility()
    np.testing.assert_allclose(np.asarray(win.scene.proxy_polydata.points), full[proxy.vertex_index], atol=1e-5)
    scrubber.setSliderDown(False)
    QTest.qWait(60)
    assert not win.scene.proxy_shown and win.scene.target_actor.GetVisibility()
    np.testing.assert_allclose(np.asarray(win.target_polydata.points), full, atol=1e-5)

    # play / pause with Space, arrows step frames
    with qtbot.waitActive(win):
        win.activateWindow()
    qtbot.keyClick(win.viewport, Qt.Key.Key_Space)
    assert win.timeline.playing
    start = win.timeline.frame
    wait_until(lambda: win.timeline.frame != start, timeout=5)
    wait_until(lambda: win.scene.proxy_shown, timeout=5)  # playing draws the proxy
    qtbot.keyClick(win.viewport, Qt.Key.Key_Space)
    assert not win.timeline.playing
    QTest.qWait(60)
    assert not win.scene.proxy_shown  # paused: the full frame
    frame = win.timeline.frame
    qtbot.keyClick(win.viewport, Qt.Key.Key_Right)
    assert win.timeline.frame == (frame + 1) % clip.frames

    # drag the selected curve's peak handle up/right: one undoable edit
    win.project.select("AU12")
    canvas = win.curve_canvas
    handles = canvas.handle_positions()
    peak = handles["peak"]
    before = win.project.clips["happiness"].curves["AU12"]
    QTest.mousePress(canvas, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, peak.toPoint())
    target = QPointF(peak.x() + 30, peak.y() + 25)
    QTest.mouseMove(canvas, target.toPoint())
    QTest.mouseRelease(canvas, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, target.toPoint())
    after = win.project.clips["happiness"].curves["AU12"]
    assert after.peak > before.peak and after.amplitude < before.amplitude
    assert (after.onset, after.offset) == (before.onset, before.offset)
    # acceleration handle: dragging it up makes the start more abrupt
    acceleration = canvas.handle_positions()["acceleration"]
    QTest.mousePress(canvas, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier, acceleration.toPoint())
    QTest.mouseMove(canvas, QPoint(acceleration.toPoint().x(), acceleration.toPoint().y() - 15))
    QTest.mouseRelease(canvas, Qt.MouseButton.LeftButton, Qt.KeyboardModifier.NoModifier,
                       QPoint(acceleration.toPoint().x(), acceleration.toPoint().y() - 15))
    assert win.project.clips["happiness"].curves["AU12"].acceleration > after.acceleration
    # the numbers: typed values, refused invalid ones
    assert win.curve_panel.set_parameter("offset", 1.1)
    assert win.project.clips["happiness"].curves["AU12"].offset == pytest.approx(1.1)
    assert not win.curve_panel.set_parameter("onset", 0.9)  # after the peak
    assert "after the peak" in win.curve_panel.error.text()
    # Ctrl+Z in the Animate step undoes curve edits, one at a time
    for _ in range(3):
        qtbot.keyClick(win.viewport, Qt.Key.Key_Z, Qt.KeyboardModifier.ControlModifier)
    assert win.project.clips["happiness"].curves["AU12"] == before


@pytest.mark.slow
def test_export_a_glb_through_the_dialog_matches_the_cli_path(fitted, tmp_path):
    from tools.gltf_validator import assert_valid_gltf

    from faceapp.pipeline.export import export_animation

    win, _ = fitted
    win.select_step("export")
    assert win.export_button.isEnabled()
    dialog = win.open_export_dialog()
    assert dialog.mesh_note.text() == ""  # the target itself, not cut: nothing to say
    dialog.set_formats(["glb", "curves"])
    dialog.folder_edit.setText(str(tmp_path / "gui"))
    assert dialog.start()
    wait_until(lambda: not dialog.running, timeout=300)
    assert dialog.error is None and dialog.result is not None
    assert dialog.progress.value() == 1000
    glb = tmp_path / "gui" / "face.glb"
    assert glb.is_file() and dialog.result["glb"] == [glb]
    report = json.loads((tmp_path / "gui" / "report.json").read_text())  # faceapp run's job report
    assert [s["status"] for s in report["stages"]] == ["given", "given", "given", "given", "done"]
    assert (tmp_path / "gui" / "registration" / "conformed.ply").is_file()
    assert_valid_gltf(glb)
    # the CLI's call on the same data writes the same bytes
    reference = export_animation(win.target.mesh, win.transfer.names, win.transfer.target_deltas,
                                 win.project.clips, tmp_path / "cli", formats=["glb", "curves"])
    assert reference.files["glb"][0].read_bytes() == glb.read_bytes()
    for name in ("curves.json",):
        assert (tmp_path / "cli" / "curves" / name).read_bytes() == (tmp_path / "gui" / "curves" / name).read_bytes()
    dialog.close()


def test_a_transfer_too_big_for_the_memory_shows_why_and_keeps_the_expressions(fitted, monkeypatch):
    """Every shape on every vertex of a multi-million-vertex scan can exceed the machine's memory:
    the window says so in one line (it had been killed by the system) and keeps what it had."""
    import faceapp.pipeline.transfer as transfer_stage

    win, _ = fitted
    before = win.project.expression_deltas
    monkeypatch.setattr(transfer_stage, "JOB_BYTES_PER_VERTEX_SHAPE", 10 ** 12)
    with DialogAnswer() as answers:
        win.start_transfer()
        wait_until(lambda: not win.transfer_running, timeout=120)
        wait_until(lambda: answers.texts, timeout=10)
    assert len(answers.texts) == 1 and "\n" not in answers.texts[0]
    assert "would need about" in answers.texts[0] and "decimate the target" in answers.texts[0]
    assert win.isVisible() and win.project.expression_deltas is before


def test_export_cancel_and_failure_leave_nothing(fitted, tmp_path):
    win, _ = fitted
    dialog = win.open_export_dialog()
    dialog.set_formats(["frames"])
    dialog.folder_edit.setText(str(tmp_path / "cancelled"))
    assert dialog.start()
    dialog.cancel_or_close()
    wait_until(lambda: not dialog.running, timeout=120)
    leftovers = list((tmp_path / "cancelled").iterdir()) if (tmp_path / "cancelled").exists() else []
    assert dialog.result is None or leftovers  # cancelled before the end: nothing half-written
    if dialog.result is None:
        assert leftovers == [] and "Cancelled" in dialog.message.text()
    # a folder that cannot be written: an error dialog, the window stays up
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    dialog.set_formats(["glb"])
    dialog.folder_edit.setText(str(blocker / "inside"))
    with DialogAnswer() as answers:
        assert dialog.start()
        wait_until(lambda: not dialog.running, timeout=120)
        wait_until(lambda: answers.texts, timeout=10)
    assert dialog.error is not None and win.isVisible()
    assert "\n" not in answers.texts[0]
    dialog.close()


@pytest.mark.slow
def test_project_round_trip_keeps_the_fit_and_the_curves(fitted, qtbot, tmp_path):
    from faceapp.core.curves import AUCurve

    win, _ = fitted
    win.project.set_curve("happiness", "AU12", AUCurve(0.05, 0.5, 1.1, 0.7, 0.4, 0.6))
    path = win.save_project(tmp_path / "walt.faceapp")
    assert path is not None and path.with_name("walt.faceapp.npz").is_file()
    other = new_window(qtbot, tmp_path)
    try:
        assert other.open_file(path)
        assert other.project.results is not None
        np.testing.assert_array_equal(other.project.results.conformed, win.project.results.conformed)
        assert other.project.clips["happiness"].curves["AU12"] == AUCurve(0.05, 0.5, 1.1, 0.7, 0.4, 0.6)
        assert other.project.options == win.project.options
        wait_until(lambda: other.project.expression_deltas is not None, timeout=300)
        np.testing.assert_allclose(other.project.expression_deltas, win.project.expression_deltas, atol=1e-5)
        assert other.step_blocker("export") is None
        # the reopened fit exports as the job's given registration
        dialog = export_through_dialog(other, ["curves"], tmp_path / "reopened")
        assert (tmp_path / "reopened" / "registration" / "conformed.ply").is_file()
        assert (tmp_path / "reopened" / "curves" / "curves.json").is_file()
        dialog.close()
    finally:
        close_window(other)


# ---------------------------------------------------------------------------------- documents
def test_unsaved_changes_prompt_on_close(qtbot, tmp_path, target_file):
    win = new_window(qtbot, tmp_path)
    assert win.open_file(target_file("suzanne"))
    win.project.landmarks.place([0.0, 0.0, 1.0])
    assert win.project.dirty and win.windowTitle().startswith("suzanne.obj *")
    with DialogAnswer(QMessageBox.StandardButton.Cancel) as answers:
        win.close()
    assert win.isVisible() and answers.texts and "unsaved changes" in answers.texts[0]
    with DialogAnswer(QMessageBox.StandardButton.Discard):
        win.close()
    assert not win.isVisible()


def test_autosave_is_offered_back_after_a_crash(qtbot, tmp_path, target_file):
    import subprocess
    import sys

    from faceapp.io.project import recovery_path

    win = new_window(qtbot, tmp_path)
    assert win.open_file(target_file("suzanne"))
    assert win.autosave() is None  # nothing to save yet
    win.project.landmarks.place([0.25, 0.5, 0.75])
    written = win.autosave()
    assert written == recovery_path(tmp_path / "recovery") and written.is_file()
    assert win.autosave() is None  # no change since
    # pretend the process died: the autosave now carries the pid of a process that has ended
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = written.with_name(f"autosave-{int(dead.stdout)}.faceapp")
    shutil.copy(written, orphan)
    win.project.mark_saved()
    win.close()
    assert not written.exists(), "a clean exit removes its own autosave"
    assert orphan.exists()

    again = new_window(qtbot, tmp_path)
    try:
        with DialogAnswer(QMessageBox.StandardButton.Yes) as answers:
            assert again.offer_recovery()
        assert "ended without saving" in answers.texts[0]
        name = again.project.landmarks.names[0]
        np.testing.assert_array_equal(again.project.landmarks.position(name), [0.25, 0.5, 0.75])
        assert again.project.dirty and again.target is not None and again.target.path.name.startswith("suzanne")
        assert not orphan.exists()
    finally:
        close_window(again)


def test_bad_project_files_show_the_reason_and_the_window_stays(qtbot, tmp_path, target_file):
    win = new_window(qtbot, tmp_path)
    try:
        assert win.open_file(target_file("suzanne"))
        broken = tmp_path / "broken.faceapp"
        broken.write_text('{"format": "faceapp-project", "version": 1, "target": ')
        newer = tmp_path / "newer.faceapp"
        newer.write_text(json.dumps({"format": "faceapp-project", "version": 7}))
        missing = tmp_path / "moved.faceapp"
        missing.write_text(json.dumps({"format": "faceapp-project", "version": 1,
                                       "target": {"path": "gone/face.obj"}, "landmarks": {
                                           "format": "faceapp-landmarks", "version": 1, "landmarks": []}}))
        for path, reason in ((broken, "corrupt project file"), (newer, "newer faceapp"), (missing, "is missing")):
            with DialogAnswer(QMessageBox.StandardButton.Cancel) as answers:
                assert win.open_file(path) is False
            assert answers.texts and reason in answers.texts[-1], answers.texts
            assert win.isVisible() and win.target.path.name.startswith("suzanne")
    finally:
        close_window(win)


def test_a_head_with_eyes_and_teeth_is_fitted_again_to_its_skin(qtbot, tmp_path, ict_dir):
    """ICT's whole head (eyeballs, teeth, lashes, eye shells): after the first fit the window
    says it fits again to the skin alone, the bar never goes back, and the result says which
    parts were left out."""
    from faceapp.core.landmarks import LandmarkSet
    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import load_mesh
    from faceapp.io.template import load_template

    template = load_template()
    target = ict_dir / "FaceXModel" / "generic_neutral_mesh.obj"
    landmarks = tmp_path / "head.landmarks.json"
    vertices = load_mesh(target).mesh.vertices
    write_landmarks(landmarks, LandmarkSet(tuple(template.landmark_names), vertices[template.landmark_ict_vertices]))
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    win.show()
    QTest.qWaitForWindowExposed(win)
    try:
        assert win.open_file(target) and win.load_landmarks(landmarks)
        panel = win.fit_panel
        seen = fit_watching_progress(win)
        assert any(label.startswith("fit 2 of 2 (the skin alone") for _, label in seen)
        left_out = win.project.results.report["registration"]["parts_left_out"]
        assert left_out["parts"] >= 40 and panel.progress.value() == 100
    finally:
        close_window(win)


def test_a_face_with_its_jaw_open_is_fitted_from_the_template_posed_like_it(qtbot, tmp_path):
    """A face whose jaw is turned 10 degrees open: after the fit the Fit panel says the face is
    not neutral and which expression the template was posed with; the expressions come from the
    template posed the same way, also after the project is saved and opened again."""
    import sys

    from faceapp.core.landmarks import LandmarkSet
    from faceapp.io.landmarks import write_landmarks
    from faceapp.io.meshes import save_mesh
    from faceapp.io.template import load_template

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import ground_truth

    template = load_template()
    case = ground_truth.make_case("posed1_jaw10_rot", template)
    target = tmp_path / "open-jaw.ply"
    save_mesh(case.mesh, target)
    landmarks = write_landmarks(tmp_path / "open-jaw.landmarks.json",
                                LandmarkSet(tuple(template.landmark_names), case.landmarks))
    win = MainWindow(recovery_dir=tmp_path / "recovery")
    win.show()
    QTest.qWaitForWindowExposed(win)
    try:
        assert win.open_file(target) and win.load_landmarks(landmarks)
        win.select_step("fit")
        assert "The face looks not neutral (jawOpen" in win.fit_panel.status.text()    # before the fit
        fit_watching_progress(win)
        rest = win.project.results.report["registration"]["rest_expression"]
        assert rest["applied"] and rest["weights"]["jawOpen"] > 0.15
        assert "The face is not neutral: fitted from the template posed like it (jawOpen" in win.fit_panel.summary.text()
        # the expressions the window shows are taken from the template posed the same way
        wait_until(lambda: win.transfer is not None and not win.transfer_running, timeout=120)
        from faceapp.core.expression_rest import posed_template

        from faceapp.core.rigid import similarity_from_points

        used = win.transfer.transfer.source_neutral       # the source, moved into the target's frame

        def apart(source):
            return np.abs(similarity_from_points(source, used).apply(source) - used).max()

        assert apart(posed_template(template, rest["weights"]).dense.neutral) < 1e-6 < apart(template.dense.neutral)
        # a saved project reopens with the same expressions (the fit's pose comes back with it)
        wait_until(lambda: win.project.expression_deltas is not None, timeout=120)
        path = win.save_project(tmp_path / "open-jaw.faceapp")
        other = new_window(qtbot, tmp_path)
        try:
            assert other.open_file(path)
            wait_until(lambda: other.project.expression_deltas is not None, timeout=300)
            np.testing.assert_allclose(other.project.expression_deltas, win.project.expression_deltas, atol=1e-5)
        finally:
            close_window(other)
    finally:
        close_window(win)
