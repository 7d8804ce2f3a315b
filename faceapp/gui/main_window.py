"""The main window: step list, step controls, viewport, timeline, menus and status bar.

Layout (after Wrap's and Faceit's workflows, see STYLE.md): the job's steps in a list on the
left, the current step's controls in a dock on the right, the 3D viewport (a
``pyvistaqt.QtInteractor``) in the middle, the timeline along the bottom, a status bar with
what is loaded or running. Steps that have no working controls yet are listed disabled with
a tooltip saying so; each later part enables its step by adding its panel.

The window holds no pipeline logic: opening a file goes through
:func:`faceapp.pipeline.target.load_target`, the same code the CLI uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import faceapp.gui  # noqa: F401  (sets QT_API=pyside6 before qtpy/pyvistaqt are imported)
from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtGui import QAction, QIcon, QKeySequence
from PySide6.QtWidgets import (QApplication, QDockWidget, QFileDialog, QFormLayout, QLabel,
                               QListWidget, QListWidgetItem, QMainWindow, QMessageBox,
                               QProgressBar, QPushButton, QStackedWidget, QVBoxLayout, QWidget)
from pyvistaqt import QtInteractor
from superqt.utils import create_worker

import faceapp
from faceapp.core.mesh import Mesh
from faceapp.errors import FaceappError
from faceapp.gui.viewport import (BACKGROUND_BOTTOM, BACKGROUND_TOP, SKIN_COLOR, TEMPLATE_COLOR,
                                  add_mesh_actor, frame_camera)

MESH_FILE_FILTER = ("Meshes and point clouds (*.obj *.ply *.stl *.off *.glb *.gltf *.vtk *.vtp);;"
                    "All files (*)")
MAX_RECENT_FILES = 8
# Background workers still running, kept alive here so a worker outlives a closed window
# (its results are then dropped) instead of being deleted while its thread runs.
RUNNING_WORKERS: set = set()
AXIS_VECTORS = {"+X": (1.0, 0.0, 0.0), "-X": (-1.0, 0.0, 0.0), "+Y": (0.0, 1.0, 0.0),
                "-Y": (0.0, -1.0, 0.0), "+Z": (0.0, 0.0, 1.0), "-Z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True)
class Step:
    """One entry of the step list: ``key``, label, and why it is unavailable (None: available)."""

    key: str
    label: str
    unavailable: str | None = None


STEPS = (
    Step("target", "1  Target"),
    Step("landmarks", "2  Landmarks", "Not available yet: landmark placement comes with a later version."),
    Step("fit", "3  Fit", "Not available yet: fitting the template to the target comes with a later version."),
    Step("expressions", "4  Expressions", "Not available yet: expression transfer comes with a later version."),
    Step("animate", "5  Animate", "Not available yet: the AU timeline comes with a later version."),
    Step("export", "6  Export", "Not available yet: exports come with a later version."),
)


def icon_path() -> Path | None:
    """The application icon (packaging/icons/faceapp.png beside the package), if present."""
    for candidate in (faceapp.resources_dir() / "icons" / "faceapp.png",
                      Path(faceapp.__file__).resolve().parent.parent / "packaging" / "icons" / "faceapp.png"):
        if candidate.is_file():
            return candidate
    return None


@lru_cache(maxsize=1)
def template_face() -> Mesh | None:
    """The template face to show (the dense template level), or None when its resources are
    missing or broken (the viewport then says so)."""
    from faceapp.io.template import load_template

    try:
        level = load_template().dense
    except FaceappError:
        return None
    return Mesh.from_triangles(level.neutral, level.triangles)


class MainWindow(QMainWindow):
    """faceapp's main window (see the module docstring for the layout)."""

    def __init__(self, parent: QWidget | None = None):
        super().__init__(parent)
        self.setWindowTitle("faceapp")
        self.setObjectName("faceapp-main-window")
        self.setAcceptDrops(True)
        path = icon_path()
        if path is not None:
            self.setWindowIcon(QIcon(str(path)))
        self.target = None  # faceapp.pipeline.target.Target once a file is open
        self.target_axes = None  # (up, forward) signed axis names of the target, once estimated
        self._describe_worker = None
        self._closed = False
        self.template = template_face()

        # off_screen=False explicitly: modules that render off-screen may have set the global
        # pyvista.OFF_SCREEN, which QtInteractor would otherwise follow (and have no interactor).
        self.viewport = QtInteractor(self, off_screen=False)
        self.viewport.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        # The keyboard belongs to the window's actions (F, W, later Space and the arrows):
        # drop VTK's one-letter interactor keys (3 = stereo, e = exit, p = pick...) and
        # pyvista's defaults (q, v, b, Up/Down...).
        self.viewport.iren.clear_key_event_callbacks()
        self.viewport.iren.interactor.RemoveObservers("CharEvent")
        self.setCentralWidget(self.viewport)

        self._build_actions()
        self._build_menus()
        self._build_steps()
        self._build_timeline()
        self._build_status_bar()
        self._restore_settings()
        self.show_template_face()

    # ------------------------------------------------------------------ construction
    def _build_actions(self) -> None:
        self.open_action = QAction("&Open...", self, shortcut=QKeySequence.StandardKey.Open,
                                   statusTip="Open a target mesh or point cloud")
        self.open_action.triggered.connect(self.choose_file)
        self.quit_action = QAction("&Quit", self, shortcut=QKeySequence.StandardKey.Quit)
        self.quit_action.triggered.connect(self.close)
        self.reset_camera_action = QAction("&Reset camera", self, shortcut=QKeySequence("F"),
                                           statusTip="Frame the shown mesh, seen from the front")
        self.reset_camera_action.triggered.connect(self.reset_camera)
        self.show_template_action = QAction("Show &template", self, checkable=True,
                                            shortcut=QKeySequence("Ctrl+T"),
                                            statusTip="Show the template face instead of the target")
        self.show_template_action.setEnabled(False)
        self.show_template_action.toggled.connect(self._on_show_template)
        self.wireframe_action = QAction("&Wireframe", self, checkable=True, shortcut=QKeySequence("W"),
                                        statusTip="Draw the mesh's edges instead of its shaded surface")
        self.wireframe_action.toggled.connect(self._apply_style)
        self.about_action = QAction("&About faceapp", self)
        self.about_action.triggered.connect(self.show_about)

    def _build_menus(self) -> None:
        menu_bar = self.menuBar()
        file_menu = menu_bar.addMenu("&File")
        file_menu.addAction(self.open_action)
        self.recent_menu = file_menu.addMenu("Open &recent")
        file_menu.addSeparator()
        file_menu.addAction(self.quit_action)
        self.view_menu = menu_bar.addMenu("&View")
        self.view_menu.addAction(self.reset_camera_action)
        self.view_menu.addAction(self.show_template_action)
        self.view_menu.addAction(self.wireframe_action)
        self.view_menu.addSeparator()
        help_menu = menu_bar.addMenu("&Help")
        help_menu.addAction(self.about_action)

    def _build_steps(self) -> None:
        self.step_list = QListWidget()
        self.step_list.setObjectName("step-list")
        for step in STEPS:
            item = QListWidgetItem(step.label)
            item.setData(Qt.ItemDataRole.UserRole, step.key)
            if step.unavailable:
                item.setFlags(item.flags() & ~Qt.ItemFlag.ItemIsEnabled)
                item.setToolTip(step.unavailable)
            self.step_list.addItem(item)
        steps_dock = QDockWidget("Steps", self)
        steps_dock.setObjectName("steps-dock")
        steps_dock.setWidget(self.step_list)
        steps_dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetMovable)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, steps_dock)

        self.step_panels = QStackedWidget()
        self.panels = {"target": self._build_target_panel()}
        for key, panel in self.panels.items():
            self.step_panels.addWidget(panel)
        self.step_dock = QDockWidget("Target", self)
        self.step_dock.setObjectName("step-dock")
        self.step_dock.setWidget(self.step_panels)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, self.step_dock)
        self.step_list.currentItemChanged.connect(self._on_step_changed)
        self.step_list.setCurrentRow(0)
        for dock in (steps_dock, self.step_dock):
            self.view_menu.addAction(dock.toggleViewAction())
        self.resizeDocks([steps_dock, self.step_dock], [180, 260], Qt.Orientation.Horizontal)

    def _build_target_panel(self) -> QWidget:
        panel = QWidget()
        layout = QVBoxLayout(panel)
        open_button = QPushButton("Open target...")
        open_button.clicked.connect(self.choose_file)
        layout.addWidget(open_button)
        self.target_labels = {}
        form = QFormLayout()
        for key, label in (("file", "File"), ("kind", "Kind"), ("vertices", "Vertices"),
                           ("faces", "Faces"), ("parts", "Parts"), ("holes", "Holes"),
                           ("size", "Size"), ("facing", "Facing")):
            value = QLabel("-")
            value.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
            self.target_labels[key] = value
            form.addRow(label, value)
        layout.addLayout(form)
        hint = QLabel("Open a face scan, sculpt or point cloud (OBJ, PLY, STL, OFF, glTF, VTK): "
                      "File > Open, or drop a file on the window.")
        hint.setWordWrap(True)
        hint.setObjectName("target-hint")
        layout.addWidget(hint)
        layout.addStretch(1)
        return panel

    def _build_timeline(self) -> None:
        label = QLabel("Timeline: not available yet (it comes with expression transfer).")
        label.setEnabled(False)
        label.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.timeline_dock = QDockWidget("Timeline", self)
        self.timeline_dock.setObjectName("timeline-dock")
        self.timeline_dock.setWidget(label)
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, self.timeline_dock)
        self.view_menu.addAction(self.timeline_dock.toggleViewAction())

    def _build_status_bar(self) -> None:
        self.busy_bar = QProgressBar()
        self.busy_bar.setRange(0, 0)  # busy indicator while a background job runs
        self.busy_bar.setMaximumWidth(120)
        self.busy_bar.setVisible(False)
        self.mesh_label = QLabel()
        self.statusBar().addPermanentWidget(self.busy_bar)
        self.statusBar().addPermanentWidget(self.mesh_label)
        self.statusBar().showMessage("Ready", 3000)

    # ------------------------------------------------------------------ settings
    def _settings(self) -> QSettings:
        return QSettings("faceapp", "faceapp")

    def _restore_settings(self) -> None:
        settings = self._settings()
        geometry = settings.value("window/geometry")
        if geometry is None or not self.restoreGeometry(geometry):
            self.resize(1280, 800)
        state = settings.value("window/state")
        if state is not None:
            self.restoreState(state)
        self._update_recent_menu()

    def recent_files(self) -> list[str]:
        """Recently opened files, newest first (kept in QSettings)."""
        value = self._settings().value("recent/files", [])
        if isinstance(value, str):
            value = [value]
        return [str(v) for v in value or []]

    def _remember_recent(self, path: Path) -> None:
        entry = str(path.resolve())
        files = [entry] + [f for f in self.recent_files() if f != entry]
        self._settings().setValue("recent/files", files[:MAX_RECENT_FILES])
        self._update_recent_menu()

    def _update_recent_menu(self) -> None:
        self.recent_menu.clear()
        files = self.recent_files()
        for file in files:
            action = self.recent_menu.addAction(Path(file).name)
            action.setToolTip(file)
            action.setStatusTip(file)
            action.triggered.connect(lambda _checked=False, f=file: self.open_file(f))
        self.recent_menu.setEnabled(bool(files))

    # ------------------------------------------------------------------ viewport
    def show_template_face(self) -> None:
        """Show the template face alone (the start screen, and View > Show template)."""
        self.viewport.remove_actor("target", render=False)
        if self.template is None:
            self.viewport.add_text("Template resources not found: File > Open a target", name="hint",
                                   position="upper_left", font_size=12, color="white")
            self.mesh_label.setText("")
        else:
            add_mesh_actor(self.viewport, self.template, "template", color=TEMPLATE_COLOR)
            self.mesh_label.setText(f"template: {self.template.n_vertices:,} vertices")
        self._apply_style(render=False)
        self.reset_camera()

    def show_target(self) -> None:
        """Show the loaded target alone."""
        self.viewport.remove_actor("template", render=False)
        self.viewport.remove_actor("hint", render=False)
        _, self.target_polydata = add_mesh_actor(self.viewport, self.target.mesh, "target",
                                                 color=SKIN_COLOR)
        mesh = self.target.mesh
        self.mesh_label.setText(f"{self.target.path.name}: {mesh.n_vertices:,} vertices, "
                                f"{mesh.n_faces:,} faces")
        self._apply_style(render=False)
        self.reset_camera()

    def shown_mesh(self) -> Mesh | None:
        """The mesh in the viewport now (the target, or the template when it is shown)."""
        if self.target is not None and not self.show_template_action.isChecked():
            return self.target.mesh
        return self.template

    def reset_camera(self) -> None:
        """Frame the shown mesh from the front (View > Reset camera, key F)."""
        mesh = self.shown_mesh()
        if mesh is not None and mesh.n_vertices:
            up = forward = None
            if mesh is not self.template and self.target_axes is not None:
                up, forward = (AXIS_VECTORS[axis] for axis in self.target_axes)
            frame_camera(self.viewport, mesh.bounds, up=up, forward=forward)
        self.viewport.render()

    def _apply_style(self, *_args, render: bool = True) -> None:
        """Surface or wireframe for the shown meshes (View > Wireframe); points stay points."""
        style = "wireframe" if self.wireframe_action.isChecked() else "surface"
        for name in ("template", "target"):
            actor = self.viewport.actors.get(name)
            if actor is not None and actor.prop.style.lower() != "points":
                actor.prop.style = style
        if render:
            self.viewport.render()

    def _on_show_template(self, checked: bool) -> None:
        if checked or self.target is None:
            self.show_template_face()
        else:
            self.show_target()

    # ------------------------------------------------------------------ opening files
    def choose_file(self) -> None:
        """File > Open: ask for a file, then open it."""
        start = self.recent_files()[0] if self.recent_files() else str(Path.home())
        path, _ = QFileDialog.getOpenFileName(self, "Open target", str(Path(start).parent), MESH_FILE_FILTER)
        if path:
            self.open_file(path)

    def open_file(self, path) -> bool:
        """Load ``path`` as the target and show it; on bad input show why and keep the window.

        Returns True when the file was opened.
        """
        from faceapp.pipeline.target import load_target

        path = Path(path)
        self.statusBar().showMessage(f"Opening {path.name}...")
        QApplication.setOverrideCursor(Qt.CursorShape.WaitCursor)
        try:
            target = load_target(path)
        except FaceappError as error:
            message = " ".join(str(error).split())
        except (OSError, MemoryError, ValueError) as error:
            message = f"{path}: {' '.join(str(error).split()) or type(error).__name__}"
        else:
            message = None
        finally:
            QApplication.restoreOverrideCursor()
        if message is not None:
            self.statusBar().showMessage(f"Could not open {path.name}", 5000)
            self.show_error("Cannot open file", message)
            return False
        self.target = target
        self.target_axes = None
        self._show_counts(target)
        self.show_template_action.setEnabled(True)
        self.show_template_action.setChecked(False)
        self.show_target()
        self._remember_recent(path)
        self.setWindowTitle(f"{path.name} - faceapp")
        note = f" ({len(target.warnings)} warnings)" if target.warnings else ""
        self.statusBar().showMessage(f"Opened {path.name}{note}", 5000)
        self._describe_in_background(target)
        return True

    def _describe_in_background(self, target) -> None:
        """Count parts and holes and estimate which way the target faces, in a worker thread;
        then fill in the Target panel and frame the target from the front."""
        from faceapp.pipeline.target import target_orientation, target_summary

        for key in ("parts", "holes", "facing"):
            self.target_labels[key].setText("...")
        self.busy_bar.setVisible(True)
        self.busy_bar.setToolTip("Describing the target: parts, holes, which way it faces")
        worker = create_worker(lambda: (target_summary(target), target_orientation(target)),
                               _start_thread=False)
        worker.returned.connect(lambda result: self._on_described(target, *result))
        worker.errored.connect(lambda error: self._on_described(target, None, None, error))
        worker.finished.connect(lambda: self._on_worker_finished(worker))
        worker.finished.connect(lambda: RUNNING_WORKERS.discard(worker))
        RUNNING_WORKERS.add(worker)
        self._describe_worker = worker
        worker.start()

    def _on_described(self, target, summary, orientation, error=None) -> None:
        if target is not self.target or self._closed:  # another file was opened meanwhile
            return
        if error is not None:
            self.statusBar().showMessage(f"Could not describe {target.path.name}: "
                                         f"{type(error).__name__}: {' '.join(str(error).split())}", 10000)
        for key in ("parts", "holes"):
            self.target_labels[key].setText(str(summary[key]) if summary is not None else "?")
        if orientation is None:
            self.target_labels["facing"].setText("unknown")
            return
        self.target_axes = (orientation.up_axis, orientation.forward_axis)
        self.target_labels["facing"].setText(f"{orientation.forward_axis}, up {orientation.up_axis}")
        self.target_labels["facing"].setToolTip(
            f"Estimated from the shape: forward confidence {orientation.forward_confidence:.2f}, "
            f"up confidence {orientation.up_confidence:.2f}")
        if not self.show_template_action.isChecked():
            self.reset_camera()

    def _on_worker_finished(self, worker) -> None:
        if worker is self._describe_worker:
            self._describe_worker = None
            if not self._closed:
                self.busy_bar.setVisible(False)

    def _show_counts(self, target) -> None:
        """What is known at once: file, kind, counts, size (parts and holes follow, see
        :meth:`_describe_in_background`)."""
        mesh = target.mesh
        size = mesh.bounds[1] - mesh.bounds[0]
        values = {"file": target.path.name, "kind": mesh.kind, "vertices": f"{mesh.n_vertices:,}",
                  "faces": f"{mesh.n_faces:,}", "size": " x ".join(f"{s:.4g}" for s in size)}
        for key, value in values.items():
            self.target_labels[key].setText(value)
        self.target_labels["file"].setToolTip(str(target.path))

    def show_error(self, title: str, message: str) -> None:
        """Show a one-line error; the window stays up."""
        QMessageBox.critical(self, title, message)

    def show_about(self) -> None:
        QMessageBox.about(
            self, "About faceapp",
            f"<b>faceapp {faceapp.__version__}</b><br>"
            "Maps FACS Action Unit expressions from the ICT-FaceKit source face onto any 3D face, "
            "animates them and exports the animation.<br><br>"
            "Source face and expressions: ICT-FaceKit, USC Institute for Creative Technologies "
            "(MIT licence).<br>Demo target: Demosthenes by ryanfb (CC BY 4.0).")

    # ------------------------------------------------------------------ events
    def _on_step_changed(self, current, _previous) -> None:
        if current is None:
            return
        key = current.data(Qt.ItemDataRole.UserRole)
        panel = self.panels.get(key)
        if panel is not None:
            self.step_panels.setCurrentWidget(panel)
            self.step_dock.setWindowTitle(current.text().split(maxsplit=1)[-1])

    def dragEnterEvent(self, event) -> None:
        if event.mimeData().hasUrls() and any(url.isLocalFile() for url in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:
        files = [url.toLocalFile() for url in event.mimeData().urls() if url.isLocalFile()]
        if files:
            event.acceptProposedAction()
            QTimer.singleShot(0, lambda: self.open_file(files[0]))

    def closeEvent(self, event) -> None:
        self._closed = True
        if self._describe_worker is not None:
            self._describe_worker.quit()
        settings = self._settings()
        settings.setValue("window/geometry", self.saveGeometry())
        settings.setValue("window/state", self.saveState())
        self.viewport.close()
        super().closeEvent(event)
