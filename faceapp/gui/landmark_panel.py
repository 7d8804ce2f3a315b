"""The Landmarks step: the 44-name list, where the current one goes, placing by clicking the target.

:class:`LandmarkPanel` shows every template landmark with its state (placed, missing, current,
and the confidence of proposed ones, flagged below 0.5), a small template view with the current
landmark highlighted, and the actions (propose, mirror from the L/R partner, remove, clear,
load/save a landmark file). :class:`LandmarkInteraction` watches the main viewport's mouse:
a click on the target places the current landmark (VTK cell picking, see
:mod:`faceapp.gui.picking`), pressing on a placed landmark and dragging moves it along the
surface (one undo step per drag); other drags rotate the camera as usual.

All landmark state lives in the session's :class:`faceapp.session.landmarking.LandmarkEditor`;
the widgets only listen to its signals and call its methods.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import faceapp.gui  # noqa: F401
from PySide6.QtCore import QEvent, QObject, QSize, Qt, QTimer
from PySide6.QtGui import QColor, QIcon, QPainter, QPen, QPixmap
from PySide6.QtWidgets import (QFileDialog, QGridLayout, QLabel, QListWidget, QListWidgetItem,
                               QPushButton, QVBoxLayout, QWidget)

from faceapp.gui.scene import LANDMARK_COLORS
from faceapp.session.landmarking import mirror_name

CHECK_BELOW = 0.5  # proposal confidence below this: "check this one" (as faceapp.pipeline.propose)
DRAG_START_PIXELS = 9.0
CLICK_SLOP_PIXELS = 4.0
LANDMARK_FILE_FILTER = "Landmark files (*.json);;All files (*)"
MISSING_COLOR = (120, 126, 136)


def _dot_icon(rgb, outline=None) -> QIcon:
    pixmap = QPixmap(14, 14)
    pixmap.fill(Qt.GlobalColor.transparent)
    painter = QPainter(pixmap)
    painter.setRenderHint(QPainter.RenderHint.Antialiasing)
    painter.setBrush(QColor(*rgb))
    painter.setPen(QPen(QColor(*(outline or rgb)), 1.5))
    painter.drawEllipse(2, 2, 10, 10)
    painter.end()
    return QIcon(pixmap)


class LandmarkPanel(QWidget):
    """The Landmarks step's controls (see the module docstring)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.editor = window.project.landmarks
        self.template = window.template
        self._icons = {state: _dot_icon(LANDMARK_COLORS.get(state, MISSING_COLOR))
                       for state in ("placed", "check", "current")}
        self._icons["missing"] = _dot_icon(MISSING_COLOR)
        self._updating = False
        self._shown_current = object()
        self._propose_worker = None
        layout = QVBoxLayout(self)
        self.summary = QLabel()
        self.summary.setObjectName("landmark-summary")
        self.summary.setWordWrap(True)
        layout.addWidget(self.summary)
        # the template view (a second OpenGL viewport) is built the first time the panel is shown:
        # it costs about 0.4 s, which the window's start need not pay
        self.template_view = None
        self._view_slot = QVBoxLayout()
        self._view_slot.setContentsMargins(0, 0, 0, 0)
        layout.addLayout(self._view_slot, 0)
        self.hint = QLabel()
        self.hint.setWordWrap(True)
        self.hint.setMinimumHeight(48)
        self.hint.setObjectName("landmark-hint")
        layout.addWidget(self.hint)
        self.list = QListWidget()
        self.list.setObjectName("landmark-list")
        self.list.setIconSize(QSize(14, 14))
        for name in self.editor.names:
            item = QListWidgetItem(name)
            item.setData(Qt.ItemDataRole.UserRole, name)
            self.list.addItem(item)
        self.list.currentItemChanged.connect(self._on_row_changed)
        layout.addWidget(self.list, 1)
        buttons = QGridLayout()
        self.propose_button = QPushButton("Propose landmarks")
        self.propose_button.setToolTip("Detect the face and place all 44 automatically (check the flagged ones)")
        self.propose_button.clicked.connect(window.propose_action.trigger)
        self.mirror_button = QPushButton("Mirror partner")
        self.mirror_button.setToolTip("Place the current landmark by mirroring its left/right partner (M)")
        self.mirror_button.clicked.connect(window.mirror_action.trigger)
        self.remove_button = QPushButton("Remove")
        self.remove_button.setToolTip("Remove the current landmark (Delete)")
        self.remove_button.clicked.connect(window.delete_landmark_action.trigger)
        self.clear_button = QPushButton("Clear all")
        self.clear_button.clicked.connect(self.clear)
        self.load_button = QPushButton("Load...")
        self.load_button.clicked.connect(window.load_landmarks_action.trigger)
        self.save_button = QPushButton("Save...")
        self.save_button.clicked.connect(window.save_landmarks_action.trigger)
        for i, button in enumerate((self.propose_button, self.mirror_button, self.remove_button,
                                    self.clear_button, self.load_button, self.save_button)):
            buttons.addWidget(button, i // 2, i % 2)
        layout.addLayout(buttons)
        self._refresh_pending = False
        self.editor.changed.connect(self.schedule_refresh)
        self.editor.current_changed.connect(lambda _name: self.schedule_refresh())
        self.refresh()

    def schedule_refresh(self) -> None:
        """Refresh once the current event is handled (a placement changes positions and the
        current landmark: one refresh)."""
        if not self._refresh_pending:
            self._refresh_pending = True
            QTimer.singleShot(0, self._refresh_now)

    def _refresh_now(self) -> None:
        if self._refresh_pending:
            self._refresh_pending = False
            self.refresh()

    # ------------------------------------------------------------------ template view
    def _build_template_view(self):
        if self.template is None:
            return None
        from pyvistaqt import QtInteractor

        import pyvista as pv

        from faceapp.core.mesh import Mesh
        from faceapp.gui.viewport import BACKGROUND_BOTTOM, BACKGROUND_TOP, TEMPLATE_COLOR, add_mesh_actor, frame_camera

        view = QtInteractor(self, off_screen=False, auto_update=False)  # renders when changed
        view.setObjectName("landmark-template-view")
        view.setMinimumSize(200, 190)
        view.setMaximumHeight(240)
        view.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        view.iren.clear_key_event_callbacks()
        view.iren.interactor.RemoveObservers("CharEvent")
        level = self.template.dense
        add_mesh_actor(view, Mesh.from_triangles(level.neutral, level.triangles), "template", color=TEMPLATE_COLOR)
        self._template_landmarks = level.landmark_positions()
        view.add_mesh(pv.PolyData(self._template_landmarks), color="#39414d", style="points", point_size=6,
                      render_points_as_spheres=True, name="all", reset_camera=False, render=False)
        frame_camera(view, np.array([level.neutral.min(axis=0), level.neutral.max(axis=0)]))
        view.camera.zoom(1.25)
        return view

    def showEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        super().showEvent(event)
        self.ensure_template_view()

    def ensure_template_view(self):
        """The template view, built on first use (None without a template)."""
        if self.template_view is None and self.template is not None:
            self.template_view = self._build_template_view()
            self._view_slot.addWidget(self.template_view)
            self._show_current_on_template(self.editor.current)
        return self.template_view

    def _show_current_on_template(self, name: str | None) -> None:
        view = self.template_view
        if view is None:
            return
        import pyvista as pv

        view.remove_actor("current", render=False)
        if name:
            point = self._template_landmarks[self.template.landmark_index(name)]
            view.add_mesh(pv.PolyData(point.reshape(1, 3)), color=LANDMARK_COLORS["current"], style="points",
                          point_size=16, render_points_as_spheres=True, name="current", reset_camera=False,
                          render=False)
        view.render()

    # ------------------------------------------------------------------ state -> widgets
    def state_of(self, name: str) -> str:
        """"current", "check" (proposed with confidence < 0.5), "placed" or "missing"."""
        if name == self.editor.current:
            return "current"
        if self.editor.position(name) is None:
            return "missing"
        confidence = self.editor.confidence(name)
        return "check" if confidence is not None and confidence < CHECK_BELOW else "placed"

    def refresh(self) -> None:
        editor = self.editor
        self._updating = True
        try:
            for row, name in enumerate(editor.names):
                item = self.list.item(row)
                state = self.state_of(name)
                confidence = editor.confidence(name)
                text = name
                if confidence is not None:
                    text += f"   {confidence:.2f}" + ("  check" if confidence < CHECK_BELOW else "")
                if state == "current" and editor.position(name) is not None:
                    text += "   (placed: click to re-place)"
                item.setText(text)
                item.setIcon(self._icons[state])
                font = item.font()
                font.setBold(state == "current")
                item.setFont(font)
                item.setToolTip({"current": "the next click on the target places it",
                                 "missing": "not placed yet",
                                 "check": "proposed with low confidence: check it",
                                 "placed": "placed"}[state])
            current = editor.current
            if current is not None:
                self.list.setCurrentRow(editor.names.index(current))
            else:
                self.list.setCurrentRow(-1)
        finally:
            self._updating = False
        placed, total = len(editor.placed()), len(editor.names)
        flagged = [n for n in editor.placed() if self.state_of(n) == "check"
                   or (editor.confidence(n) is not None and editor.confidence(n) < CHECK_BELOW)]
        summary = f"{placed} of {total} placed"
        if flagged:
            summary += f", {len(flagged)} to check"
        self.summary.setText(summary)
        if current is None:
            self.hint.setText("Every landmark is placed. Select one in the list to re-place it, "
                              "or drag a landmark on the target to move it.")
        else:
            partner = mirror_name(current)
            extra = f" ({partner} placed: Mirror partner can place it)" if partner and \
                editor.position(partner) is not None else ""
            self.hint.setText(f"Click on the target to place <b>{current}</b>{extra}.")
        self.mirror_button.setEnabled(current is not None and editor.mirror_proposal(current) is not None)
        self.remove_button.setEnabled(current is not None and editor.position(current) is not None)
        self.clear_button.setEnabled(bool(editor.placed()))
        self.save_button.setEnabled(bool(editor.placed()))
        if current != self._shown_current:
            self._shown_current = current
            self._show_current_on_template(current)

    def _on_row_changed(self, item, _previous) -> None:
        if self._updating or item is None:
            return
        self.editor.select(item.data(Qt.ItemDataRole.UserRole))

    def clear(self) -> None:
        self.editor.clear()

    def close_view(self) -> None:
        if self.template_view is not None:
            self.template_view.close()


class LandmarkInteraction(QObject):
    """Mouse handling on the main viewport while the Landmarks step is active.

    window : the main window (``project.landmarks``, ``scene``, ``picker``, ``statusBar()``)
    """

    def __init__(self, window):
        super().__init__(window)
        self.window = window
        self.active = False
        self._press = None  # (x, y) of the left press
        self._candidate = None  # the placed landmark under the press (a drag would move it)
        self._dragging = None  # name of the landmark being dragged
        self._drag_position = None
        self._restore_current = None
        self.last_click_seconds = None  # click -> landmark drawn, for the benchmark
        window.viewport.installEventFilter(self)

    @property
    def editor(self):
        return self.window.project.landmarks

    def landmark_at(self, x: float, y: float) -> str | None:
        """The placed landmark drawn within DRAG_START_PIXELS of widget position (x, y), if any."""
        from faceapp.gui.picking import world_to_widget

        placed = self.editor.placed()
        if not placed:
            return None
        points = np.array([self.editor.position(n) for n in placed])
        screen = world_to_widget(self.window.viewport, points)
        distance = np.hypot(screen[:, 0] - x, screen[:, 1] - y)
        best = int(np.argmin(distance))
        return placed[best] if distance[best] <= DRAG_START_PIXELS else None

    def eventFilter(self, watched, event) -> bool:  # noqa: N802 (Qt's name)
        if not self.active or self.window.target is None:
            return False
        kind = event.type()
        if kind == QEvent.Type.MouseButtonPress and event.button() == Qt.MouseButton.LeftButton \
                and event.modifiers() == Qt.KeyboardModifier.NoModifier:
            x, y = event.position().x(), event.position().y()
            self._press = (x, y)
            name = self.landmark_at(x, y)
            if name is not None:
                # on a placed landmark: a drag moves it, a click still places the current one
                self._candidate, self._drag_position = name, None
                return True  # no camera rotation from here
            self._candidate = None
            return False
        if kind == QEvent.Type.MouseMove and self._candidate is not None:
            x, y = event.position().x(), event.position().y()
            if self._dragging is None and np.hypot(x - self._press[0], y - self._press[1]) > CLICK_SLOP_PIXELS:
                self._dragging = self._candidate
                self._restore_current = self.editor.current
                self.window.statusBar().showMessage(f"Moving {self._dragging}: drag along the surface", 3000)
            if self._dragging is not None:
                point = self.window.picker.pick(x, y)
                if point is not None:
                    self._drag_position = point
                    self.window.draw_landmarks(override={self._dragging: point})
                    self.window.render_now()
            return True
        if kind == QEvent.Type.MouseButtonRelease and event.button() == Qt.MouseButton.LeftButton:
            x, y = event.position().x(), event.position().y()
            press, self._press = self._press, None
            candidate, self._candidate = self._candidate, None
            if self._dragging is not None:
                name, point = self._dragging, self._drag_position
                self._dragging = None
                if point is not None:
                    self.editor.move(name, point)
                    self.window.statusBar().showMessage(f"Moved {name}", 3000)
                restore = self._restore_current
                if restore is not None and restore != self.editor.current:
                    self.editor.select(restore)
                self.window.draw_landmarks()
                return True
            if press is not None and np.hypot(x - press[0], y - press[1]) <= CLICK_SLOP_PIXELS:
                self.click(x, y)
            return candidate is not None
        return False

    def click(self, x: float, y: float) -> str | None:
        """Place the current landmark at the target point under (x, y); returns its name or None."""
        started = time.perf_counter()
        editor = self.editor
        if editor.current is None:
            self.window.statusBar().showMessage("Every landmark is placed: select one in the list to re-place it",
                                                4000)
            return None
        point = self.window.picker.pick(x, y)
        if point is None:
            self.window.statusBar().showMessage("Missed the target: click on its surface", 3000)
            return None
        name = editor.place(point)  # the editor's signals redraw the landmarks (one render)
        self.window.render_now()
        self.last_click_seconds = time.perf_counter() - started
        following = editor.current
        self.window.statusBar().showMessage(
            f"Placed {name}" + (f"; next: {following}" if following else "; all landmarks placed"), 4000)
        return name


def choose_landmark_file(parent, save: bool, start: Path | None = None) -> Path | None:
    """Ask for a landmark file to open or save (None when cancelled)."""
    folder = str(start or Path.home())
    if save:
        path, _ = QFileDialog.getSaveFileName(parent, "Save landmarks", folder, LANDMARK_FILE_FILTER)
    else:
        path, _ = QFileDialog.getOpenFileName(parent, "Load landmarks", folder, LANDMARK_FILE_FILTER)
    return Path(path) if path else None

