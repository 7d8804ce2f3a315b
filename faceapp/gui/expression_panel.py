"""The Expressions step: every AU with a slider, previewed live on the target.

After a fit, :func:`transfer_job` runs :func:`faceapp.pipeline.transfer.transfer_to_target`
(what ``faceapp run`` runs) in a worker thread: every source shape and AU is transferred to
the conformed template and mapped onto the target. The panel lists the template's AUs (FACS
number, name, side); moving a slider sets the project's preview weight and the window shows
``neutral + sum_k w_k D_k`` on the target at once (:class:`faceapp.gui.timeline.Animator`).
Selecting a row selects that AU for the deviation colour map.

Above the table, the project's transfer settings (:class:`faceapp.core.transfer_settings.TransferSettings`,
saved with it): the method, the unfolding, and cutting a scan's fused lips and eyelids open
(:func:`faceapp.pipeline.transfer.transfer_to_opened_target`). Changing one transfers again; with
the cut, the expressions, the viewport and the exports are on the cut mesh (more vertices: the
window's :attr:`~faceapp.gui.main_window.MainWindow.expression_mesh`).
"""

from __future__ import annotations

import faceapp.gui  # noqa: F401
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QComboBox, QHBoxLayout, QHeaderView, QLabel,
                               QPushButton, QSlider, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget)

from faceapp.core.transfer_settings import METHODS, TransferSettings  # no scipy: cheap at start-up

SLIDER_STEPS = 100
SIDE_NAMES = {"L": "left", "R": "right", "both": "both"}


def transfer_job(mesh, conformed, template, face_size: float, settings=None, rest=None):
    """Transfer every source shape and AU onto ``mesh`` with ``settings`` (a TransferSettings;
    None: the defaults), cutting its fused lips and lids open first when they say so (a
    worker-thread job); ``rest``: the fit report's ``rest_expression`` (the target's own
    expression the template was posed with). Returns (TargetTransfer, OpeningCut: the mesh the
    expressions are on)."""
    from faceapp.pipeline.transfer import transfer_to_opened_target

    settings = settings or TransferSettings()
    return transfer_to_opened_target(mesh, conformed, template, face_size=face_size,
                                     cut_openings=settings.cut_openings, method=settings.method,
                                     unfold=settings.unfold, quality=False, rest=rest)


def opening_names(openings) -> str:
    """"mouth", "mouth and left eye", "mouth, left eye and right eye" of opening keys
    ("mouth", "eye_L", "eye_R")."""
    words = [OPENING_WORDS.get(name, name) for name in openings]
    return " and ".join(words) if len(words) < 3 else f"{', '.join(words[:-1])} and {words[-1]}"


def fused_note(openings) -> str:
    """One line about the target's fused openings ("mouth", "eye_L", ...), or ""."""
    if not openings:
        return ""
    one = len(openings) == 1
    it = "it" if one else "them"
    return (f"The target's {opening_names(openings)} {'is' if one else 'are'} closed (one surface), so the "
            f"shapes that open {it} only stretch {it}: tick \u201c{CUT_LABEL}\u201d to cut {it} open.")


def cut_note(info) -> str:
    """One line about the openings a cut opened ({opening: {"cut_vertices", ...}}), or ""."""
    opened = {name: entry["cut_vertices"] for name, entry in (info or {}).items() if entry.get("cut_vertices")}
    if not opened:
        return ""
    split = sum(opened.values())
    return (f"Cut open along the template's lines: the {opening_names(opened)} ({split:,} vertices split); "
            "the expressions and the exports are on the cut mesh.")


OPENING_WORDS = {"mouth": "mouth", "eye_L": "left eye", "eye_R": "right eye"}
CUT_LABEL = "Cut closed lips and eyelids open"
METHOD_LABELS = {"localmap": "local map (default)", "paper": "the paper's 1-ring transforms",
                 "copy": "plain copy", "sumner": "Sumner-Popovi\u0107 deformation transfer"}


class ExpressionPanel(QWidget):
    """AU table with preview sliders (see the module docstring)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.project = window.project
        self.template = window.template
        self._updating = False
        layout = QVBoxLayout(self)
        self.status = QLabel()
        self.status.setObjectName("expression-status")
        self.status.setWordWrap(True)
        layout.addWidget(self.status)
        layout.addLayout(self._build_settings())
        entries = self.template.aus if self.template is not None else ()
        self.keys = [entry.key for entry in entries]
        self.table = QTableWidget(len(entries), 5)
        self.table.setObjectName("au-table")
        self.table.setHorizontalHeaderLabels(["AU", "Name", "Side", "Weight", ""])
        header = self.table.horizontalHeader()
        header.setSectionResizeMode(1, QHeaderView.ResizeMode.Stretch)
        for column in (0, 2, 4):
            header.setSectionResizeMode(column, QHeaderView.ResizeMode.ResizeToContents)
        header.setSectionResizeMode(3, QHeaderView.ResizeMode.Fixed)
        self.table.setColumnWidth(3, 100)
        self.table.setMinimumWidth(330)
        self.table.verticalHeader().setVisible(False)
        self.table.verticalHeader().setDefaultSectionSize(24)
        self.table.setWordWrap(False)
        self.table.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QAbstractItemView.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.sliders: dict[str, QSlider] = {}
        self.values: dict[str, QLabel] = {}
        for row, entry in enumerate(entries):
            number = QTableWidgetItem(f"{entry.au}")
            number.setData(Qt.ItemDataRole.UserRole, entry.key)
            number.setToolTip(entry.key + (f" ({entry.note})" if entry.note else ""))
            self.table.setItem(row, 0, number)
            self.table.setItem(row, 1, QTableWidgetItem(entry.name))
            self.table.setItem(row, 2, QTableWidgetItem(SIDE_NAMES.get(entry.side, entry.side)))
            slider = QSlider(Qt.Orientation.Horizontal)
            slider.setRange(0, SLIDER_STEPS)
            slider.setObjectName(f"slider-{entry.key}")
            slider.setToolTip(f"{entry.key}: preview weight")
            slider.valueChanged.connect(lambda value, key=entry.key: self._on_slider(key, value))
            self.table.setCellWidget(row, 3, slider)
            value = QLabel("0.00")
            self.table.setCellWidget(row, 4, value)
            self.sliders[entry.key] = slider
            self.values[entry.key] = value
        self.table.itemSelectionChanged.connect(self._on_selection)
        layout.addWidget(self.table, 1)
        row = QHBoxLayout()
        reset = QPushButton("Reset sliders")
        reset.clicked.connect(self.reset)
        row.addWidget(reset)
        layout.addLayout(row)
        self.project.changed.connect(self._on_project_changed)
        self.refresh()

    def _build_settings(self) -> QVBoxLayout:
        """The transfer settings (the project's TransferSettings): method, unfolding, cutting."""
        box = QVBoxLayout()
        row = QHBoxLayout()
        row.addWidget(QLabel("Method"))
        self.method_combo = QComboBox()
        self.method_combo.setObjectName("transfer-method")
        self.method_combo.setToolTip("How each source expression is carried onto this face "
                                     "(faceapp run --method); the local map keeps a stretched face's "
                                     "expressions stretched alike")
        for method in METHODS:
            self.method_combo.addItem(METHOD_LABELS.get(method, method), method)
        self.method_combo.currentIndexChanged.connect(self._on_settings)
        row.addWidget(self.method_combo, 1)
        box.addLayout(row)
        self.unfold_check = QCheckBox("Open the folds the transfer adds")
        self.unfold_check.setObjectName("transfer-unfold")
        self.unfold_check.setToolTip("Untangle the triangles a shape turns over on this face although the "
                                     "source shape does not (off: faceapp run --no-unfold, linear shapes)")
        self.unfold_check.toggled.connect(self._on_settings)
        box.addWidget(self.unfold_check)
        self.cut_check = QCheckBox(CUT_LABEL)
        self.cut_check.setObjectName("transfer-cut")
        self.cut_check.setToolTip("A scan's lips and eyelids are often one surface: cut it along the fitted "
                                  "template's lip and lid lines so that jawOpen and the blinks open them "
                                  "(faceapp run --cut-openings). The exports then write the cut mesh.")
        self.cut_check.toggled.connect(self._on_settings)
        box.addWidget(self.cut_check)
        self._show_settings()
        return box

    def _show_settings(self) -> None:
        settings = self.project.transfer_settings
        self._updating = True
        try:
            self.method_combo.setCurrentIndex(max(self.method_combo.findData(settings.method), 0))
            self.unfold_check.setChecked(settings.unfold)
            self.cut_check.setChecked(settings.cut_openings)
        finally:
            self._updating = False
        window = self.window
        usable = window.template is not None and self.project.results is not None
        for widget in (self.method_combo, self.unfold_check, self.cut_check):
            widget.setEnabled(usable)
        if window.target is not None and window.target.mesh.is_points:
            self.cut_check.setEnabled(False)   # a point cloud has no surface to cut
            self.cut_check.setToolTip("A point cloud has no lips or eyelids joined by a surface: nothing to cut.")

    def _on_settings(self, *_args) -> None:
        if self._updating:
            return
        self.project.set_transfer_settings(TransferSettings(
            method=self.method_combo.currentData(), unfold=self.unfold_check.isChecked(),
            cut_openings=self.cut_check.isChecked()))

    def set_transfer(self, method: str | None = None, unfold: bool | None = None,
                     cut_openings: bool | None = None) -> None:
        """Change the transfer settings through the controls (as the user would)."""
        if method is not None:
            self.method_combo.setCurrentIndex(self.method_combo.findData(method))
        if unfold is not None:
            self.unfold_check.setChecked(unfold)
        if cut_openings is not None:
            self.cut_check.setChecked(cut_openings)

    def notes(self) -> list[str]:
        """What the status line says about the transfer: folds opened, openings closed or cut."""
        window = self.window
        transfer = window.transfer
        if transfer is None:
            return []
        notes = [transfer.folds_summary()]
        if self.project.transfer_settings.cut_openings and window.opened is not None and \
                not window.opened.mesh.is_points:
            notes.append(cut_note(window.opened.info) or "No closed lips or eyelids found to cut: they are open.")
        notes.append(fused_note(transfer.fused_opening_names))
        return [note for note in notes if note]

    def blocker(self) -> str | None:
        """Why the AUs cannot be previewed now, or None."""
        if self.window.template is None:
            return "The template resources are missing."
        if self.project.results is None:
            return "Run the fit first: the expressions are transferred from the fitted template."
        if self.project.expression_deltas is None:
            return "Transferring the expressions to the target..." if self.window.transfer_running else \
                "The expressions are not transferred yet."
        return None

    def refresh(self) -> None:
        reason = self.blocker()
        self.table.setEnabled(reason is None)
        if reason is not None:
            self.status.setText(reason)
        else:
            n = len(self.project.expression_names)
            self.status.setText("\n".join([f"{n} shapes and AUs on the target. Move a slider to preview any "
                                           "combination; select a row for its deviation map."] + self.notes()))
        self._show_settings()
        self._updating = True
        try:
            for key, slider in self.sliders.items():
                weight = self.project.preview.get(key, 0.0)
                slider.setValue(int(round(weight * SLIDER_STEPS)))
                self.values[key].setText(f"{weight:.2f}")
            selected = self.project.selected
            if selected in self.keys:
                self.table.selectRow(self.keys.index(selected))
        finally:
            self._updating = False

    def _on_slider(self, key: str, value: int) -> None:
        if self._updating:
            return
        weight = value / SLIDER_STEPS
        self.values[key].setText(f"{weight:.2f}")
        self.project.set_preview(key, weight)
        self.window.show_preview()

    def _on_selection(self) -> None:
        if self._updating:
            return
        rows = self.table.selectionModel().selectedRows()
        if rows:
            self.project.select(self.keys[rows[0].row()])

    def set_weight(self, key: str, weight: float) -> None:
        """Move one slider (as the user would)."""
        self.sliders[key].setValue(int(round(weight * SLIDER_STEPS)))

    def reset(self) -> None:
        self.project.clear_preview()
        self.refresh()
        self.window.show_preview()

    def _on_project_changed(self, aspect: str) -> None:
        if aspect in ("results", "expressions", "selection", "transfer"):
            self.refresh()
