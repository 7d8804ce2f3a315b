"""The main window: step list, step controls, viewport, timeline, menus and status bar.

Layout (after Wrap's and Faceit's workflows, see STYLE.md): the job's steps in a list on the
left (Target, Landmarks, Fit, Maps, Expressions, Animate, Export), the current step's controls
in a dock on the right, the 3D viewport (a ``pyvistaqt.QtInteractor``) in the middle, the
timeline and curve editor along the bottom, a status bar with what is loaded or running. A
step that cannot run yet says why in its tooltip and its panel ("3 landmarks missing").

The window holds no pipeline logic and no document state: the document is the session's
:class:`faceapp.session.project.Project` (landmarks, options, fit, clips; saved as a project
file, autosaved for recovery); files are opened through :mod:`faceapp.pipeline.target`, the
fit is :func:`faceapp.pipeline.register.register_target`, the expressions
:func:`faceapp.pipeline.transfer.transfer_to_target`, the exports
:func:`faceapp.pipeline.export.export_animation`, each in a worker thread
(:mod:`faceapp.gui.workers`); only the GUI thread touches widgets and VTK.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

import faceapp.gui  # noqa: F401  (sets QT_API=pyside6 before qtpy/pyvistaqt are imported)
from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtGui import QAction, QActionGroup, QBrush, QColor, QIcon, QKeySequence
from PySide6.QtWidgets import (QApplication, QComboBox, QDockWidget, QFileDialog, QFormLayout, QLabel, QListWidget,
                               QListWidgetItem, QMainWindow, QMessageBox, QPushButton, QScrollArea,
                               QStackedWidget, QVBoxLayout, QWidget)
from pyvistaqt import QtInteractor

import faceapp
from faceapp.core.mesh import Mesh
from faceapp.errors import FaceappError, ProjectTargetError
from faceapp.gui.viewport import (BACKGROUND_BOTTOM, BACKGROUND_TOP, TEMPLATE_COLOR, add_mesh_actor, frame_camera)
from faceapp.gui.workers import RUNNING_WORKERS, error_text, start_worker  # noqa: F401 (RUNNING_WORKERS: tests)

MESH_FILE_FILTER = ("Meshes, point clouds and projects (*.obj *.ply *.stl *.off *.glb *.gltf *.vtk *.vtp *.faceapp);;"
                    "Meshes and point clouds (*.obj *.ply *.stl *.off *.glb *.gltf *.vtk *.vtp);;"
                    "faceapp projects (*.faceapp);;All files (*)")
PROJECT_FILE_FILTER = "faceapp projects (*.faceapp);;All files (*)"
MAX_RECENT_FILES = 8
#: autosave period while there are unsaved changes (a crash loses at most this much work)
AUTOSAVE_MS = 30_000
AXIS_VECTORS = {"+X": (1.0, 0.0, 0.0), "-X": (-1.0, 0.0, 0.0), "+Y": (0.0, 1.0, 0.0),
                "-Y": (0.0, -1.0, 0.0), "+Z": (0.0, 0.0, 1.0), "-Z": (0.0, 0.0, -1.0)}
UNAVAILABLE_COLOR = QColor("#8a9099")
#: the steps that show the landmarks on the target
LANDMARK_STEPS = ("target", "landmarks", "fit")


@dataclass(frozen=True)
class Step:
    """One entry of the step list: ``key`` and label."""

    key: str
    label: str


STEPS = (
    Step("target", "1  Target"),
    Step("landmarks", "2  Landmarks"),
    Step("fit", "3  Fit"),
    Step("maps", "4  Maps"),
    Step("expressions", "5  Expressions"),
    Step("animate", "6  Animate"),
    Step("export", "7  Export"),
)


def icon_path() -> Path | None:
    """The application icon (packaging/icons/faceapp.png beside the package), if present."""
    for candidate in (faceapp.resources_dir() / "icons" / "faceapp.png",
                      Path(faceapp.__file__).resolve().parent.parent / "packaging" / "icons" / "faceapp.png"):
        if candidate.is_file():
            return candidate
    return None


@lru_cache(maxsize=1)
def template_model():
    """The template (:class:`faceapp.io.template.Template`), or None when its resources are
    missing or broken (the window then says so and still opens files)."""
    from faceapp.io.template import load_template

    try:
        return load_template()
    except FaceappError:
        return None


@lru_cache(maxsize=1)
def template_face() -> Mesh | None:
    """The template face to show on the start screen (the dense level), or None."""
    template = template_model()
    if template is None:
        return None
    return Mesh.from_triangles(template.dense.neutral, template.dense.triangles)


def clear_template_cache() -> None:
    """Forget the loaded template (tests that change ``FACEAPP_RESOURCES``)."""
    template_model.cache_clear()
    template_face.cache_clear()


def starting_clips(template) -> tuple[dict, str | None]:
    """The shipped emotion presets ({name: Clip}) and a problem message (None when fine)."""
    from faceapp.io.emotions import load_emotions

    try:
        known = None if template is None else [e.key for e in template.aus] + list(template.shape_names)
        return load_emotions(known_keys=known), None
    except FaceappError as error:
        return {}, error_text(error)


class MainWindow(QMainWindow):
    """faceapp's main window (see the module docstring).

    recovery_dir : where autosaves go (default :func:`faceapp.io.project.recovery_dir`)
    """

    def __init__(self, parent: QWidget | None = None, recovery_dir=None):
        super().__init__(parent)
        from faceapp.gui.picking import SurfacePicker
        from faceapp.gui.scene import Scene
        from faceapp.io.project import recovery_dir as default_recovery_dir
        from faceapp.session.project import Project
        from faceapp.session.timeline import Timeline

        self.setWindowTitle("faceapp")
        self.setObjectName("faceapp-main-window")
        self.setAcceptDrops(True)
        path = icon_path()
        if path is not None:
            self.setWindowIcon(QIcon(str(path)))
        self.closed = False
        self.target = None  # faceapp.pipeline.target.Target once a file is open
        self.target_axes = None  # (up, forward) signed axis names of the target, once estimated
        self.transfer = None  # faceapp.pipeline.transfer.TargetTransfer of the current fit
        self.opened = None  # the transfer's OpeningCut: the mesh the expressions are on (target or cut copy)
        self._transfer_generation = 0  # bumped by every transfer started: a superseded one's result is dropped
        self.registration = None  # the TargetRegistration of a fit run in this window (None after a load)
        self.animator = None  # faceapp.gui.timeline.Animator over the transfer's deltas
        self.display = "neutral"  # what the target shows: "neutral", "preview" (sliders) or "clip"
        self.transfer_running = False
        self._loading_project = False
        self._render_pending = False
        self._describe_worker = None
        self._transfer_worker = None
        self._busy: dict[str, str] = {}
        self.recovery_dir = Path(recovery_dir) if recovery_dir is not None else default_recovery_dir()
        self.template = template_model()
        self.template_mesh = template_face()
        clips, clip_problem = starting_clips(self.template)
        names = self.template.landmark_names if self.template is not None else ()
        self.project = Project(names, clips)
        self.timeline = Timeline(loop=True)

        # off_screen=False explicitly: modules that render off-screen may have set the global
        # pyvista.OFF_SCREEN, which QtInteractor would otherwise follow (and have no interactor).
        # auto_update=False: pyvistaqt otherwise re-renders the whole scene 5 times a second whatever
        # changed (measured: half the CPU while scrubbing under software OpenGL); every change here
        # renders explicitly (scene methods, request_render) and the interactor renders camera moves.
        self.viewport = QtInteractor(self, off_screen=False, auto_update=False)
        self.viewport.set_background(BACKGROUND_BOTTOM, top=BACKGROUND_TOP)
        # No anti-aliasing: with software OpenGL (Mesa llvmpipe, Xvfb) pyvista's default 4x MSAA
        # made every frame of a 100k-triangle target 4x slower (measured 0.94 s -> 0.21 s on a
        # loaded machine) and FXAA still cost half as much again; scrubbing speed matters more.
        self.viewport.render_window.SetMultiSamples(0)
        # The keyboard belongs to the window's actions (F, W, Space, the arrows...): drop VTK's
        # one-letter interactor keys (3 = stereo, e = exit, p = pick...) and pyvista's defaults.
        self.viewport.iren.clear_key_event_callbacks()
        self.viewport.iren.interactor.RemoveObservers("CharEvent")
        self.setCentralWidget(self.viewport)
        self.scene = Scene(self.viewport, self.template)
        self.picker = SurfacePicker(self.viewport, self.scene)

        self._build_actions()
        self._build_menus()
        self._build_steps()
        self._build_timeline()
        self._build_status_bar()
        self._restore_settings()
        self.project.changed.connect(self._on_project_changed)
        self.project.landmarks.current_changed.connect(lambda _name: self.draw_landmarks())
        self.autosave_timer = QTimer(self)
        self.autosave_timer.setInterval(AUTOSAVE_MS)
        self.autosave_timer.timeout.connect(self.autosave)
        self.autosave_timer.start()
        self.show_template_face()
        self.update_steps()
        if clip_problem:
            self.statusBar().showMessage(f"Emotion presets not loaded: {clip_problem}", 10000)

    # ------------------------------------------------------------------ construction
    def _action(self, text: str, slot, shortcut=None, tip: str = "", checkable: bool = False) -> QAction:
        action = QAction(text, self, checkable=checkable)
        if shortcut is not None:
            action.setShortcut(QKeySequence(shortcut))
        if tip:
            action.setStatusTip(tip)
            action.setToolTip(tip)
        (action.toggled if checkable else action.triggered).connect(slot)
        self.addAction(action)  # shortcuts work whatever has the focus
        return action

    def _build_actions(self) -> None:
        Key = QKeySequence.StandardKey
        self.open_action = self._action("&Open...", self.choose_file, Key.Open,
                                        "Open a target mesh, point cloud or faceapp project")
        self.save_action = self._action("&Save project", lambda: self.save_project(), Key.Save,
                                        "Save the project (target reference, landmarks, parameters, fit, curves)")
        self.save_as_action = self._action("Save project &as...", lambda: self.save_project(ask=True),
                                           "Ctrl+Shift+S", "Save the project under a new name")
        self.load_landmarks_action = self._action("&Load landmarks...", self.load_landmarks, None,
                                                  "Read a landmark file for the target")
        self.save_landmarks_action = self._action("Save &landmarks...", self.save_landmarks, None,
                                                  "Write the placed landmarks as a landmark file")
        self.export_action = self._action("&Export...", self.open_export_dialog, "Ctrl+E",
                                          "Export the animation (glb, frames, video, curves, shapes)")
        self.quit_action = self._action("&Quit", self.close, Key.Quit)
        self.undo_action = self._action("&Undo", self.undo, "Ctrl+Z", "Undo the last landmark or curve edit")
        self.redo_action = self._action("&Redo", self.redo, "Ctrl+Shift+Z", "Redo")
        self.delete_landmark_action = self._action("&Remove landmark", self.delete_landmark, "Delete",
                                                   "Remove the current landmark")
        self.mirror_action = self._action("&Mirror partner", self.mirror_landmark, "M",
                                          "Place the current landmark by mirroring its left/right partner")
        self.propose_action = self._action("&Propose landmarks", self.propose_landmarks, "Ctrl+P",
                                           "Detect the face and propose all 44 landmarks")
        self.run_fit_action = self._action("&Run fit", lambda: self.fit_panel.run(), "Ctrl+R",
                                           "Fit the template to the target")
        self.cancel_fit_action = self._action("&Cancel fit", lambda: self.fit_panel.cancel(), "Escape",
                                              "Stop the running fit at its next iteration")
        self.play_action = self._action("&Play / pause", self.toggle_play, "Space", "Play or pause the clip")
        self.next_frame_action = self._action("&Next frame", lambda: self.step_frame(1), "Right")
        self.previous_frame_action = self._action("P&revious frame", lambda: self.step_frame(-1), "Left")
        self.reset_camera_action = self._action("&Reset camera", self.reset_camera, "F",
                                                "Frame the shown mesh, seen from the front")
        self.show_template_action = self._action("Show &template only", self._on_show_template, "Ctrl+T",
                                                 "Show the template face instead of the target", checkable=True)
        self.show_template_action.setEnabled(False)
        self.template_mode_actions = {}
        group = QActionGroup(self)
        for mode, label in (("hidden", "Template &hidden"), ("beside", "Template &beside the target"),
                            ("overlay", "Template &overlaid")):
            action = QAction(label, self, checkable=True)
            action.setData(mode)
            group.addAction(action)
            action.triggered.connect(lambda _checked=False, m=mode: self.set_template_mode(m))
            self.template_mode_actions[mode] = action
        self.template_mode_actions["hidden"].setChecked(True)
        self.wireframe_action = self._action("&Wireframe", self._apply_style, "W",
                                             "Draw the mesh's edges instead of its shaded surface", checkable=True)
        self.about_action = self._action("&About faceapp", self.show_about)

    def _build_menus(self) -> None:
        menu_bar = self.menuBar()
        file_menu = menu_bar.addMenu("&File")
        file_menu.addAction(self.open_action)
        self.recent_menu = file_menu.addMenu("Open &recent")
        file_menu.addSeparator()
        for action in (self.save_action, self.save_as_action):
            file_menu.addAction(action)
        file_menu.addSeparator()
        for action in (self.load_landmarks_action, self.save_landmarks_action, self.export_action):
            file_menu.addAction(action)
        file_menu.addSeparator()
        file_menu.addAction(self.quit_action)
        edit_menu = menu_bar.addMenu("&Edit")
        for action in (self.undo_action, self.redo_action):
            edit_menu.addAction(action)
        edit_menu.addSeparator()
        for action in (self.delete_landmark_action, self.mirror_action, self.propose_action):
            edit_menu.addAction(action)
        self.view_menu = menu_bar.addMenu("&View")
        self.view_menu.addAction(self.reset_camera_action)
        self.view_menu.addAction(self.show_template_action)
        for action in self.template_mode_actions.values():
            self.view_menu.addAction(action)
        self.view_menu.addAction(self.wireframe_action)
        self.view_menu.addSeparator()
        fit_menu = menu_bar.addMenu("F&it")
        fit_menu.addAction(self.run_fit_action)
        fit_menu.addAction(self.cancel_fit_action)
        animation_menu = menu_bar.addMenu("&Animation")
        for action in (self.play_action, self.next_frame_action, self.previous_frame_action):
            animation_menu.addAction(action)
        help_menu = menu_bar.addMenu("&Help")
        help_menu.addAction(self.about_action)

    def _build_steps(self) -> None:
        from faceapp.gui.curve_editor import CurveCanvas, CurvePanel
        from faceapp.gui.expression_panel import ExpressionPanel
        from faceapp.gui.fit_panel import FitPanel
        from faceapp.gui.landmark_panel import LandmarkInteraction, LandmarkPanel
        from faceapp.gui.maps_panel import MapsPanel

        self.step_list = QListWidget()
        self.step_list.setObjectName("step-list")
        for step in STEPS:
            item = QListWidgetItem(step.label)
            item.setData(Qt.ItemDataRole.UserRole, step.key)
            self.step_list.addItem(item)
        steps_dock = QDockWidget("Steps", self)
        steps_dock.setObjectName("steps-dock")
        steps_dock.setWidget(self.step_list)
        steps_dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetMovable)
        self.addDockWidget(Qt.DockWidgetArea.LeftDockWidgetArea, steps_dock)

        self.curve_canvas = CurveCanvas(self)
        self.landmark_panel = LandmarkPanel(self)
        self.landmarking = LandmarkInteraction(self)
        self.fit_panel = FitPanel(self)
        self.maps_panel = MapsPanel(self)
        self.expression_panel = ExpressionPanel(self)
        self.curve_panel = CurvePanel(self, self.curve_canvas)
        self.panels = {"target": self._build_target_panel(), "landmarks": self.landmark_panel,
                       "fit": self.fit_panel, "maps": self.maps_panel, "expressions": self.expression_panel,
                       "animate": self.curve_panel, "export": self._build_export_panel()}
        self.step_panels = QStackedWidget()
        self._panel_pages = {}
        for key, panel in self.panels.items():
            page = QScrollArea()
            page.setWidgetResizable(True)
            page.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
            page.setWidget(panel)
            self._panel_pages[key] = page
            self.step_panels.addWidget(page)
        self.step_dock = QDockWidget("Target", self)
        self.step_dock.setObjectName("step-dock")
        self.step_dock.setWidget(self.step_panels)
        self.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, self.step_dock)
        self.step_list.currentItemChanged.connect(self._on_step_changed)
        self.step_list.setCurrentRow(0)
        for dock in (steps_dock, self.step_dock):
            self.view_menu.addAction(dock.toggleViewAction())
        self.resizeDocks([steps_dock, self.step_dock], [150, 360], Qt.Orientation.Horizontal)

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
        self.template_mode_combo = QComboBox()
        self.template_mode_combo.setObjectName("template-mode")
        for mode, label in (("hidden", "hidden"), ("beside", "beside the target"), ("overlay", "overlaid")):
            self.template_mode_combo.addItem(label, mode)
        self.template_mode_combo.currentIndexChanged.connect(
            lambda i: self.set_template_mode(self.template_mode_combo.itemData(i)))
        form.addRow("Template", self.template_mode_combo)
        layout.addLayout(form)
        hint = QLabel("Open a face scan, sculpt or point cloud (OBJ, PLY, STL, OFF, glTF, VTK) or a faceapp "
                      "project: File > Open, or drop a file on the window.")
        hint.setWordWrap(True)
        hint.setObjectName("target-hint")
        layout.addWidget(hint)
        layout.addStretch(1)
        return panel

    def _build_export_panel(self) -> QWidget:
        panel = QWidget()
        layout = QVBoxLayout(panel)
        self.export_status = QLabel()
        self.export_status.setWordWrap(True)
        layout.addWidget(self.export_status)
        button = QPushButton("Export...")
        button.setObjectName("export-open")
        button.clicked.connect(self.open_export_dialog)
        self.export_button = button
        layout.addWidget(button)
        layout.addStretch(1)
        return panel

    def _build_timeline(self) -> None:
        from faceapp.gui.timeline import TimelineBar

        self.timeline_bar = TimelineBar(self)
        holder = QWidget()
        layout = QVBoxLayout(holder)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(0)
        layout.addWidget(self.timeline_bar)
        layout.addWidget(self.curve_canvas, 1)
        self.timeline_dock = QDockWidget("Timeline", self)
        self.timeline_dock.setObjectName("timeline-dock")
        self.timeline_dock.setWidget(holder)
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, self.timeline_dock)
        self.resizeDocks([self.timeline_dock], [190], Qt.Orientation.Vertical)
        self.view_menu.addAction(self.timeline_dock.toggleViewAction())

    def _build_status_bar(self) -> None:
        # what runs in the background, as still text: an animated (indeterminate) progress bar
        # makes Qt recompose the whole OpenGL window at every animation step, which under a
        # software renderer cost a running fit ~25% of its time and ~40% of the CPU
        self.busy_bar = QLabel()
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
            self.resize(1380, 860)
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
        entry = str(Path(path).resolve())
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

    # ------------------------------------------------------------------ busy indicator
    def set_busy(self, key: str, text: str | None) -> None:
        """Show (text) or clear (None) one background job in the status bar's busy indicator."""
        if text is None:
            self._busy.pop(key, None)
        else:
            self._busy[key] = text
        if self.closed:
            return
        self.busy_bar.setVisible(bool(self._busy))
        self.busy_bar.setText("Working: " + "; ".join(self._busy.values()) if self._busy else "")
        self.busy_bar.setToolTip("; ".join(self._busy.values()))

    # ------------------------------------------------------------------ viewport
    @property
    def target_polydata(self):
        """The target's PolyData in the viewport (None without a target)."""
        return self.scene.target_polydata

    def show_template_face(self) -> None:
        """Show the template face alone (the start screen, and View > Show template only)."""
        for name in ("target", "template", "hint"):
            self.viewport.remove_actor(name, render=False)
        self.scene.drop_proxy()
        self.scene.set_landmarks(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), None, render=False)
        for name in list(self.viewport.scalar_bars.keys()):
            self.viewport.remove_scalar_bar(name, render=False)
        self.scene.template_actor = None
        if self.template_mesh is None:
            self.viewport.add_text("Template resources not found: File > Open a target", name="hint",
                                   position="upper_left", font_size=12, color="white")
            self.mesh_label.setText("")
        else:
            add_mesh_actor(self.viewport, self.template_mesh, "template", color=TEMPLATE_COLOR)
            self.mesh_label.setText(f"template: {self.template_mesh.n_vertices:,} vertices")
        self._apply_style(render=False)
        self.reset_camera()

    def show_target(self) -> None:
        """Show the loaded target (with the template as its mode says, the landmarks, the map)."""
        self.viewport.remove_actor("template", render=False)
        self.viewport.remove_actor("hint", render=False)
        scene = self.scene
        map_state = scene.map_state
        if map_state is not None:
            scene.show_map(*map_state[:2], clim=map_state[2], title=map_state[3], cmap=map_state[4], render=False)
        else:
            scene.add_target_actor()
            scene.update_template(render=False)
        self._show_mesh_label()
        self.draw_landmarks(render=False)
        self._apply_style(render=False)
        self.reset_camera()

    def _show_mesh_label(self) -> None:
        mesh = self.expression_mesh
        added = mesh.n_vertices - self.target.mesh.n_vertices
        cut = f" (cut open: {added:,} vertices added)" if added else ""
        self.mesh_label.setText(f"{self.target.path.name}: {mesh.n_vertices:,} vertices, {mesh.n_faces:,} faces{cut}")

    @property
    def showing_target(self) -> bool:
        return self.target is not None and not self.show_template_action.isChecked()

    def shown_mesh(self) -> Mesh | None:
        """The mesh in the viewport now (the target, or the template when it is shown)."""
        if self.showing_target:
            return self.expression_mesh
        return self.template_mesh

    @property
    def expression_mesh(self) -> Mesh | None:
        """The mesh the expressions are on: the target, or its copy cut open along fused lips and
        lids (the Expressions step's setting)."""
        if self.opened is not None:
            return self.opened.mesh
        return None if self.target is None else self.target.mesh

    def expression_target(self):
        """The loaded Target with the expressions' mesh (what the exports write)."""
        from dataclasses import replace

        return None if self.target is None else replace(self.target, mesh=self.expression_mesh)

    def values_on_shown_mesh(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex values of the loaded target (N,) for the shown mesh: a cut mesh's copies
        take the value of the vertex they copy."""
        if self.opened is not None and len(values) != self.opened.mesh.n_vertices:
            return np.asarray(values)[self.opened.vertex_source]
        return values

    def _drop_transfer(self) -> None:
        """Forget the transferred expressions (a new fit, target or transfer setting); a cut mesh
        in the viewport gives way to the target again."""
        self._transfer_generation += 1
        self.transfer = self.animator = self.opened = None
        self.transfer_running = False
        self.set_busy("transfer", None)
        self._show_expression_mesh()

    def _show_expression_mesh(self) -> None:
        """Put :attr:`expression_mesh` in the viewport when another mesh is there (the camera,
        landmarks, template and colour map stay)."""
        mesh = self.expression_mesh
        if mesh is None or self.scene.target is None or self.scene.target is mesh:
            return
        axes = self.scene.axes
        self.scene.set_target(mesh)
        self.scene.axes = axes
        self._place_template()
        if self.showing_target:
            self.draw_landmarks(render=False)
            self._apply_style(render=False)
            self._show_mesh_label()
            self.maps_panel.apply()
        else:
            self.show_template_face()

    def reset_camera(self) -> None:
        """Frame the shown mesh from the front (View > Reset camera, key F)."""
        mesh = self.shown_mesh()
        if mesh is not None and mesh.n_vertices:
            up = forward = None
            bounds = mesh.bounds
            if mesh is not self.template_mesh and self.target_axes is not None:
                up, forward = (AXIS_VECTORS[axis] for axis in self.target_axes)
            if mesh is not self.template_mesh and self.scene.template_actor is not None:
                shown = self.scene.template_points()
                bounds = np.array([np.minimum(bounds[0], shown.min(axis=0)), np.maximum(bounds[1], shown.max(axis=0))])
            frame_camera(self.viewport, bounds, up=up, forward=forward)
        self.viewport.render()

    def _apply_style(self, *_args, render: bool = True) -> None:
        """Surface or wireframe for the shown meshes (View > Wireframe); points stay points."""
        style = "wireframe" if self.wireframe_action.isChecked() else "surface"
        actor = self.viewport.actors.get("target")
        if actor is not None and actor.prop.style.lower() != "points":
            actor.prop.style = style
        if not self.showing_target:
            actor = self.viewport.actors.get("template")
            if actor is not None:
                actor.prop.style = style
        if render:
            self.viewport.render()

    def _on_show_template(self, checked: bool) -> None:
        if checked or self.target is None:
            self.show_template_face()
        else:
            self.show_target()
        self._sync_interaction()

    def set_template_mode(self, mode: str, render: bool = True) -> None:
        """Template hidden, beside the target or overlaid on it (View menu, Target panel)."""
        if mode is None:
            return
        self.template_mode_actions[mode].setChecked(True)
        index = self.template_mode_combo.findData(mode)
        if index >= 0 and self.template_mode_combo.currentIndex() != index:
            self.template_mode_combo.blockSignals(True)
            self.template_mode_combo.setCurrentIndex(index)
            self.template_mode_combo.blockSignals(False)
        if not self.showing_target:
            self.scene.template_mode = mode
            return
        self.scene.set_template_mode(mode, render=render)

    def _place_template(self) -> None:
        """Place the source template in the target frame: by the fit when there is one, else by
        the placed landmarks (4 or more), else by the target's axes and size."""
        if self.template is None or self.target is None:
            return
        scene = self.scene
        results = self.project.results
        if results is not None:
            scene.set_template_placement(self.template.dense.neutral, results.conformed, render=False)
            scene.set_template_vertices(results.conformed, "dense", render=False)
            return
        editor = self.project.landmarks
        placed = editor.placed()
        template_points = self.template.dense.landmark_positions()
        index = [self.template.landmark_index(n) for n in placed]
        points = np.array([editor.position(n) for n in placed]).reshape(-1, 3)
        scene.set_template_placement(template_points[index], points, render=False)
        if not self.fit_panel.running:
            scene.set_template_vertices(None, "dense", render=False)

    # ------------------------------------------------------------------ landmarks in the viewport
    def draw_landmarks(self, override: dict | None = None, render: bool = True) -> None:
        """Draw the placed landmarks (placed green, to-check orange) and the current one (yellow, big)."""
        from faceapp.gui.landmark_panel import CHECK_BELOW
        from faceapp.gui.scene import LANDMARK_COLORS

        if not self.showing_target:
            return
        editor = self.project.landmarks
        if self.current_step() not in LANDMARK_STEPS:  # expressions move the face, not the landmarks
            self.scene.set_landmarks(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), None, render=False)
            if render:
                self.request_render()
            return
        names = editor.placed()
        positions = {n: editor.position(n) for n in names}
        positions.update(override or {})
        names = list(positions)
        colors = []
        for name in names:
            confidence = editor.confidence(name)
            colors.append(LANDMARK_COLORS["check" if confidence is not None and confidence < CHECK_BELOW
                                          else "placed"])
        current = editor.current
        current_point = positions.get(current) if current is not None else None
        if override:
            current_point = next(iter(override.values()))
        self.scene.set_landmarks(np.array([positions[n] for n in names]).reshape(-1, 3),
                                 np.array(colors, dtype=np.uint8).reshape(-1, 3), current_point, render=False)
        if render:
            self.request_render()

    def request_render(self) -> None:
        """Render once the current event is handled (several changes in one event: one render)."""
        if not self._render_pending:
            self._render_pending = True
            QTimer.singleShot(0, self.render_now)

    def render_now(self) -> None:
        """Render now if a render was requested (only the landmark layer when nothing else changed)."""
        if self._render_pending and not self.closed:
            self._render_pending = False
            self.scene.render()

    def _sync_interaction(self) -> None:
        """Clicks place landmarks only in the Landmarks step, on the shown target."""
        self.landmarking.active = self.current_step() == "landmarks" and self.showing_target

    # ------------------------------------------------------------------ steps
    def current_step(self) -> str:
        item = self.step_list.currentItem()
        return item.data(Qt.ItemDataRole.UserRole) if item is not None else "target"

    def select_step(self, key: str) -> None:
        keys = [s.key for s in STEPS]
        self.step_list.setCurrentRow(keys.index(key))

    def step_blocker(self, key: str) -> str | None:
        """Why a step cannot do its work yet, or None."""
        if key == "target":
            return None
        if self.template is None:
            return "The template resources are missing."
        if self.target is None:
            return "Open a target first."
        if key == "landmarks":
            return None
        if key == "fit":
            return self.fit_panel.blocker()
        if self.project.results is None:
            reason = self.fit_panel.blocker()
            return reason if reason is not None else "Run the fit first."
        if key == "maps":
            return None
        if self.project.expression_deltas is None:
            return "Transferring the expressions..." if self.transfer_running else "The expressions are not transferred yet."
        return None

    def update_steps(self) -> None:
        for row, step in enumerate(STEPS):
            item = self.step_list.item(row)
            reason = self.step_blocker(step.key)
            item.setToolTip(reason or "")
            item.setForeground(QBrush(UNAVAILABLE_COLOR) if reason else QBrush())
        export_reason = self.step_blocker("export")
        self.export_status.setText(export_reason or "Write the animation of the target: glb, frames, video, "
                                                    "curves or shapes.")
        self.export_button.setEnabled(export_reason is None)
        self.export_action.setEnabled(export_reason is None)
        editor = self.project.landmarks
        if self.current_step() == "animate":
            self.undo_action.setEnabled(self.project.can_undo_clips)
            self.redo_action.setEnabled(self.project.can_redo_clips)
        else:
            self.undo_action.setEnabled(editor.can_undo)
            self.redo_action.setEnabled(editor.can_redo)
        has_target = self.target is not None and self.template is not None
        self.propose_action.setEnabled(has_target and not self._busy.get("propose"))
        self.load_landmarks_action.setEnabled(has_target)
        self.save_landmarks_action.setEnabled(bool(editor.placed()))
        self.save_action.setEnabled(self.target is not None)
        self.save_as_action.setEnabled(self.target is not None)
        title = self.project.name + (" *" if self.project.dirty else "")
        self.setWindowTitle(f"{title} - faceapp" if self.target is not None or self.project.path else "faceapp")

    def _on_step_changed(self, current, _previous) -> None:
        if current is None:
            return
        key = current.data(Qt.ItemDataRole.UserRole)
        page = self._panel_pages.get(key)
        if page is not None:
            self.step_panels.setCurrentWidget(page)
            self.step_dock.setWindowTitle(current.text().split(maxsplit=1)[-1])
        self.draw_landmarks()
        if key == "expressions":
            self.show_preview()
        elif key == "animate":
            self.show_clip_frame()
        self._sync_interaction()
        self.update_steps()

    def _on_project_changed(self, aspect: str) -> None:
        if self.closed or self._loading_project:
            return
        if aspect == "landmarks":
            self.draw_landmarks()
            if self.project.results is None and self.scene.template_mode != "hidden" and self.showing_target:
                self._place_template()
                self.scene.update_template(render=False)
        elif aspect == "transfer":
            self.timeline.pause()
            self._drop_transfer()
            self.display = "neutral"
            self.scene.reset_target_vertices()
            if self.project.results is not None:
                self.start_transfer()
        elif aspect == "results":
            self._drop_transfer()
            if self.fit_panel.last_registration is not None and self.project.results is not None and \
                    self.fit_panel.last_results is self.project.results:
                self.registration = self.fit_panel.last_registration
            else:
                self.registration = None
            self.display = "neutral"
            self.scene.reset_target_vertices(render=False)
            self._place_template()
            self.scene.update_template()
            if self.project.results is not None:
                self.start_transfer()
        elif aspect == "clips" and self.display == "clip":
            self.show_clip_frame()
        self.update_steps()

    # ------------------------------------------------------------------ expressions
    def start_transfer(self) -> None:
        """Transfer every shape and AU onto the target in the background (after a fit or a load)."""
        from faceapp.gui.timeline import playback_job

        results, target = self.project.results, self.target
        if results is None or target is None or self.template is None:
            return
        settings = self.project.transfer_settings
        self._transfer_generation += 1
        generation = self._transfer_generation
        self.transfer_running = True
        self.set_busy("transfer", "Transferring the expressions")
        cutting = "Cutting the closed lips and eyelids open and transferring" if settings.cut_openings \
            else "Transferring"
        self.statusBar().showMessage(f"{cutting} the expressions to the target ({settings.method})...")

        def current() -> bool:
            return (not self.closed and generation == self._transfer_generation and self.target is target
                    and self.project.results is results)

        def done(outcome):
            if not current():
                return
            from faceapp.gui.timeline import Animator

            transfer, opened, proxy = outcome
            self.transfer, self.opened = transfer, opened
            self.animator = Animator(opened.mesh.vertices, transfer.names, transfer.target_deltas, proxy)
            self._show_expression_mesh()
            self.project.set_expressions(transfer.names, transfer.target_deltas)
            self.statusBar().showMessage(f"{len(transfer.names)} shapes and AUs transferred to the target", 6000)
            self.expression_panel.refresh()
            if self.current_step() == "expressions":
                self.show_preview()
            elif self.current_step() == "animate":
                self.show_clip_frame()

        def failed(error):
            if current():
                self.show_error("Expression transfer failed", error_text(error))

        def finished():
            if self.closed or generation != self._transfer_generation:
                return
            self.transfer_running = False
            self.set_busy("transfer", None)
            self.update_steps()
            self.expression_panel.refresh()

        rest = (results.report or {}).get("registration", {}).get("rest_expression")
        self._transfer_worker = start_worker(playback_job, target.mesh, results.conformed, self.template,
                                             results.face_size, settings, rest, on_return=done, on_error=failed,
                                             on_finish=finished)

    def show_preview(self) -> None:
        """The target with the AU sliders' weights (the Expressions step)."""
        if self.animator is None or not self.showing_target:
            return
        self.display = "preview"
        self.scene.set_target_vertices(self.animator.preview_frame(self.project.preview))

    def show_clip_frame(self, proxy: bool = False) -> None:
        """The target at the timeline's frame of the current clip; with ``proxy`` (the timeline
        moving fast: scrubber dragged, playback) the animator's playback proxy when there is one."""
        if self.animator is None or not self.showing_target:
            self.curve_canvas.update()
            return
        clip = self.project.clips.get(self.project.current_clip or "")
        if clip is None:
            return
        self.display = "clip"
        animator, frame = self.animator, self.timeline.frame
        if not (proxy and self.scene.proxy_drawable(animator.proxy)
                and self.scene.set_proxy_vertices(animator.proxy, animator.clip_frame(clip, frame, proxy=True))):
            self.scene.set_target_vertices(animator.clip_frame(clip, frame))
        self.curve_canvas.update()

    def toggle_play(self) -> None:
        self.timeline.toggle()

    def step_frame(self, count: int) -> None:
        self.timeline.pause()
        self.display = "clip"
        self.timeline.step(count)
        self.show_clip_frame()

    # ------------------------------------------------------------------ landmark actions
    def undo(self) -> None:
        if self.current_step() == "animate":
            self.project.undo_clips()
        else:
            self.project.landmarks.undo()
        self.update_steps()

    def redo(self) -> None:
        if self.current_step() == "animate":
            self.project.redo_clips()
        else:
            self.project.landmarks.redo()
        self.update_steps()

    def delete_landmark(self) -> None:
        editor = self.project.landmarks
        if editor.current is not None and editor.position(editor.current) is not None:
            name = editor.current
            editor.remove(name)
            self.statusBar().showMessage(f"Removed {name}", 3000)

    def built_surface_index(self):
        """The target's SurfaceIndex if :meth:`surface_index` has built it already, else None (a
        fit then builds its own in its worker thread instead of blocking the window)."""
        return self._surface if getattr(self, "_surface_for", None) is self.target else None

    def surface_index(self):
        """The target's SurfaceIndex (built once per target) for snapping points onto it."""
        if self.built_surface_index() is None:
            from faceapp.core.correspondence import SurfaceIndex

            self._surface = SurfaceIndex.from_mesh(self.target.mesh)
            self._surface_for = self.target
        return self._surface

    def mirror_landmark(self) -> None:
        """Place the current landmark at its mirrored L/R partner, snapped onto the surface."""
        editor = self.project.landmarks
        name = editor.current
        proposal = None if name is None or self.target is None else editor.mirror_proposal(name)
        if proposal is None:
            self.statusBar().showMessage("Mirroring needs the partner placed and two left/right pairs", 4000)
            return
        snapped = self.surface_index().closest(proposal.reshape(1, 3)).points[0]
        editor.place(snapped, name=name)
        self.statusBar().showMessage(f"Placed {name} by mirroring its partner", 4000)

    def propose_landmarks(self) -> None:
        """Run the automatic landmark proposal in the background (a child process, see
        :mod:`faceapp.gui.proposal`); the result is one undo step."""
        from faceapp.gui.proposal import propose_in_child_process

        target = self.target
        if target is None or self.template is None or "propose" in self._busy:
            return
        self.set_busy("propose", "Proposing landmarks")
        self.statusBar().showMessage("Proposing landmarks (detecting the face)...")
        self.update_steps()

        def done(proposal):
            if self.closed or self.target is not target:
                return
            positions = {n: p for n, p in zip(proposal.names, proposal.positions)}
            confidence = {n: float(c) for n, c in zip(proposal.names, proposal.confidence)}
            self.project.landmarks.set_all(positions, confidence, label="propose landmarks")
            flagged = len(proposal.flagged)
            self.statusBar().showMessage(f"Proposed {len(positions)} landmarks in {proposal.seconds:.1f} s"
                                         + (f"; {flagged} to check (orange)" if flagged else ""), 10000)

        def failed(error):
            if not self.closed:
                self.show_error("Landmark proposal failed", error_text(error))

        def finished():
            self.set_busy("propose", None)
            if not self.closed:
                self.update_steps()

        start_worker(propose_in_child_process, target.path, on_return=done, on_error=failed, on_finish=finished)

    def load_landmarks(self, path=None) -> bool:
        from faceapp.gui.landmark_panel import choose_landmark_file
        from faceapp.io.landmarks import read_landmarks

        if self.target is None or self.template is None:
            return False
        if path is None:
            path = choose_landmark_file(self, save=False, start=self.target.path.parent)
            if path is None:
                return False
        try:
            landmarks = read_landmarks(path, known_names=self.template.landmark_names)
        except FaceappError as error:
            self.show_error("Cannot load landmarks", error_text(error))
            return False
        self.project.landmarks.set_all(landmarks.as_dict(), landmarks.proposed_confidence(), label="load landmarks")
        self.statusBar().showMessage(f"Loaded {len(landmarks)} landmarks from {Path(path).name}", 5000)
        return True

    def save_landmarks(self, path=None) -> Path | None:
        from faceapp.gui.landmark_panel import choose_landmark_file
        from faceapp.io.landmarks import write_landmarks

        if path is None:
            start = self.target.path.with_suffix(".landmarks.json") if self.target is not None else None
            path = choose_landmark_file(self, save=True, start=start)
            if path is None:
                return None
        try:
            written = write_landmarks(path, self.project.landmark_set())
        except (FaceappError, OSError) as error:
            self.show_error("Cannot save landmarks", error_text(error))
            return None
        self.statusBar().showMessage(f"Saved {len(self.project.landmarks.placed())} landmarks to {Path(path).name}", 5000)
        return written

    # ------------------------------------------------------------------ opening files
    def choose_file(self) -> None:
        """File > Open: ask for a file, then open it."""
        start = self.recent_files()[0] if self.recent_files() else str(Path.home())
        path, _ = QFileDialog.getOpenFileName(self, "Open target or project", str(Path(start).parent), MESH_FILE_FILTER)
        if path:
            self.open_file(path)

    def open_file(self, path) -> bool:
        """Open ``path``: a project (.faceapp) or a target mesh / point cloud; on bad input show why
        and keep the window as it was. Returns True when the file was opened."""
        from faceapp.io.project import PROJECT_SUFFIX

        path = Path(path)
        if path.suffix.lower() == PROJECT_SUFFIX:
            return self.open_project(path)
        target = self._load_target(path)
        if target is None:
            return False
        from faceapp.io.project import target_reference

        self.project.set_target(target_reference(path))
        self._show_new_target(target)
        return True

    def _load_target(self, path: Path):
        """The pipeline Target of ``path``, or None after showing why it cannot be read."""
        from faceapp.pipeline.target import load_target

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
            return None
        return target

    def _show_new_target(self, target) -> None:
        """Show a freshly loaded target (its landmarks and fit are the project's)."""
        path = target.path
        self.timeline.pause()
        self.target = target
        self.target_axes = None
        self._transfer_generation += 1
        self.transfer = self.animator = self.opened = None
        self.registration = None
        self.display = "neutral"
        self._show_counts(target)
        self.scene.set_target(target.mesh)
        self.show_template_action.setEnabled(True)
        self.show_template_action.blockSignals(True)
        self.show_template_action.setChecked(False)
        self.show_template_action.blockSignals(False)
        self._place_template()
        self.show_target()
        self._remember_recent(path)
        note = f" ({len(target.warnings)} warnings)" if target.warnings else ""
        self.statusBar().showMessage(f"Opened {path.name}{note}", 5000)
        self._describe_in_background(target)
        if self.project.results is not None:
            self.start_transfer()
        self.maps_panel.apply()
        self._sync_interaction()
        self.update_steps()

    def _describe_in_background(self, target) -> None:
        """Count parts and holes and estimate which way the target faces, in a worker thread;
        then fill in the Target panel and frame the target from the front."""
        from faceapp.pipeline.target import target_orientation, target_summary

        for key in ("parts", "holes", "facing"):
            self.target_labels[key].setText("...")
        self.set_busy("describe", "Describing the target: parts, holes, which way it faces")
        self._describe_worker = start_worker(
            lambda: (target_summary(target), target_orientation(target)),
            on_return=lambda result: self._on_described(target, *result),
            on_error=lambda error: self._on_described(target, None, None, error),
            on_finish=lambda: self._on_describe_finished(target))

    def _on_described(self, target, summary, orientation, error=None) -> None:
        if target is not self.target or self.closed:  # another file was opened meanwhile
            return
        if error is not None:
            self.statusBar().showMessage(f"Could not describe {target.path.name}: {error_text(error)}", 10000)
        for key in ("parts", "holes"):
            self.target_labels[key].setText(str(summary[key]) if summary is not None else "?")
        repeated = summary.get("repeated_vertices", 0) if summary is not None else 0
        self.target_labels["parts"].setToolTip(
            f"Counted with the {repeated} vertices the file repeats (texture seams) joined" if repeated else "")
        if orientation is None:
            self.target_labels["facing"].setText("unknown")
            return
        self.target_axes = (orientation.up_axis, orientation.forward_axis)
        self.scene.axes = tuple(np.array(AXIS_VECTORS[a]) for a in self.target_axes)
        self.target_labels["facing"].setText(f"{orientation.forward_axis}, up {orientation.up_axis}")
        self.target_labels["facing"].setToolTip(
            f"Estimated from the shape: forward confidence {orientation.forward_confidence:.2f}, "
            f"up confidence {orientation.up_confidence:.2f}")
        if self.scene.template_mode != "hidden" and self.project.results is None:
            self._place_template()
            self.scene.update_template(render=False)
        if self.showing_target:
            self.reset_camera()

    def _on_describe_finished(self, target) -> None:
        if target is self.target or self.target is None:
            self._describe_worker = None
        self.set_busy("describe", None)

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

    # ------------------------------------------------------------------ projects
    def open_project(self, path, target_path=None) -> bool:
        """Open a project file: its target, landmarks, parameters, fit and clips."""
        from faceapp.session.project import read_project_data

        path = Path(path)
        if not self.confirm_discard("open another project"):
            return False
        try:
            data = read_project_data(path, target_path=target_path)
        except ProjectTargetError as error:
            located = self._locate_target(error)
            return self.open_project(path, target_path=located) if located is not None else False
        except FaceappError as error:
            self.show_error("Cannot open project", error_text(error))
            return False
        target = None
        if data.target is not None:
            target = self._load_target(data.target.path)
            if target is None:
                return False
        self.timeline.pause()
        self._loading_project = True
        try:
            self.project.adopt(data, path)
        except FaceappError as error:
            self.show_error("Cannot open project", error_text(error))
            return False
        finally:
            self._loading_project = False
        self.fit_panel.show_options()
        self.timeline_bar.fill_clips()
        self.timeline.set_frame(self.project.frame)
        self.maps_panel.fill_shapes()
        if target is not None:
            self._show_new_target(target)
        else:
            self.target = None
            self.scene.set_target(None)
            self.show_template_face()
        self._remember_recent(path)
        warnings = self.project.warnings
        if warnings:
            self.statusBar().showMessage(warnings[0], 10000)
            QMessageBox.warning(self, "Project opened with warnings", "\n".join(warnings))
        self.update_steps()
        return True

    def _locate_target(self, error) -> Path | None:
        box = QMessageBox(QMessageBox.Icon.Warning, "Target not found", error_text(error), parent=self)
        locate = box.addButton("Locate...", QMessageBox.ButtonRole.AcceptRole)
        box.addButton(QMessageBox.StandardButton.Cancel)
        box.exec()
        if box.clickedButton() is not locate:
            return None
        path, _ = QFileDialog.getOpenFileName(self, "Locate the target", str(Path.home()), MESH_FILE_FILTER)
        return Path(path) if path else None

    def save_project(self, path=None, ask: bool = False) -> Path | None:
        """File > Save project (Ctrl+S): to its file, or ask where the first time; None if cancelled or failed."""
        from faceapp.io.project import PROJECT_SUFFIX
        from faceapp.session.project import discard_recovery

        if path is None and (ask or self.project.path is None):
            start = self.project.path or (self.target.path.with_suffix(PROJECT_SUFFIX) if self.target else Path.home())
            chosen, _ = QFileDialog.getSaveFileName(self, "Save project", str(start), PROJECT_FILE_FILTER)
            if not chosen:
                return None
            path = Path(chosen)
        try:
            written = self.project.save(path)
        except (FaceappError, OSError) as error:
            self.show_error("Cannot save project", error_text(error))
            return None
        discard_recovery(self.recovery_dir)
        self._remember_recent(written)
        self.statusBar().showMessage(f"Saved {written.name}", 5000)
        self.update_steps()
        return written

    def autosave(self) -> Path | None:
        """Write the recovery file when there are changes since the last save or autosave."""
        if not self.project.needs_autosave():
            return None
        try:
            path = self.project.write_recovery(self.recovery_dir)
        except (FaceappError, OSError) as error:
            self.statusBar().showMessage(f"Autosave failed: {error_text(error)}", 8000)
            return None
        self.statusBar().showMessage("Autosaved", 2000)
        return path

    def offer_recovery(self) -> bool:
        """At start: offer back the work an earlier faceapp left unsaved (its autosave)."""
        from faceapp.io.project import remove_project_files
        from faceapp.session.project import recovery_candidates

        candidates = recovery_candidates(self.recovery_dir)
        if not candidates:
            return False
        file, info = candidates[0]
        what = Path(info["recovery_of"]).name if info.get("recovery_of") else (info.get("target") or "an untitled project")
        answer = QMessageBox.question(
            self, "Recover unsaved work",
            f"faceapp ended without saving {what} (autosaved {info.get('autosaved') or 'earlier'}). Recover it?",
            QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No, QMessageBox.StandardButton.Yes)
        recovered = False
        if answer == QMessageBox.StandardButton.Yes:
            recovered = self.open_project(file)
        if recovered or answer == QMessageBox.StandardButton.No:
            for other, _ in candidates:
                remove_project_files(other)
        if recovered:
            self.statusBar().showMessage(f"Recovered {what}: save it to keep it", 10000)
            self.update_steps()
        return recovered

    def confirm_discard(self, doing: str = "close") -> bool:
        """Ask about unsaved changes: True to go on (saved or discarded), False to stay."""
        if not self.project.dirty:
            return True
        box = QMessageBox(QMessageBox.Icon.Question, "Unsaved changes",
                          f"{self.project.name} has unsaved changes. Save them before you {doing}?", parent=self)
        box.setObjectName("unsaved-changes")
        box.setStandardButtons(QMessageBox.StandardButton.Save | QMessageBox.StandardButton.Discard
                               | QMessageBox.StandardButton.Cancel)
        box.setDefaultButton(QMessageBox.StandardButton.Save)
        answer = box.exec()
        if answer == QMessageBox.StandardButton.Save:
            return self.save_project() is not None
        return answer == QMessageBox.StandardButton.Discard

    # ------------------------------------------------------------------ export
    def default_export_folder(self) -> Path | None:
        if self.project.path is not None:
            return self.project.path.with_name(self.project.path.stem + "-export")
        if self.target is not None:
            return self.target.path.with_name(self.target.path.stem + "-export")
        return None

    def open_export_dialog(self):
        """The Export dialog (non-modal; returned for tests)."""
        from faceapp.gui.export_dialog import ExportDialog

        reason = self.step_blocker("export")
        if reason is not None:
            self.show_error("Nothing to export yet", reason)
            return None
        dialog = ExportDialog(self)
        dialog.setModal(False)
        dialog.show()
        self.export_dialog = dialog
        return dialog

    # ------------------------------------------------------------------ messages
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

    def on_fit_finished(self) -> None:
        self.update_steps()

    def show_fit_or_placement(self) -> None:
        """After a cancelled or failed fit: back to the last fit, or the landmark placement."""
        self._place_template()
        self.scene.update_template()

    # ------------------------------------------------------------------ events
    def dragEnterEvent(self, event) -> None:
        if event.mimeData().hasUrls() and any(url.isLocalFile() for url in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:
        files = [url.toLocalFile() for url in event.mimeData().urls() if url.isLocalFile()]
        if files:
            event.acceptProposedAction()
            QTimer.singleShot(0, lambda: self.open_file(files[0]))

    def closeEvent(self, event) -> None:
        from faceapp.session.project import discard_recovery

        if not self.closed and not self.confirm_discard("close"):
            event.ignore()
            return
        self.closed = True
        self.autosave_timer.stop()
        self.timeline_bar.stop()
        for worker in (self._describe_worker, self.fit_panel.worker):
            if worker is not None:
                worker.quit()
        discard_recovery(self.recovery_dir)
        settings = self._settings()
        settings.setValue("window/geometry", self.saveGeometry())
        settings.setValue("window/state", self.saveState())
        self.landmark_panel.close_view()
        self.viewport.close()
        super().closeEvent(event)
