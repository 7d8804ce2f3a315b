"""The Expressions step: every AU with a slider, previewed live on the target.

After a fit, :func:`transfer_job` runs :func:`faceapp.pipeline.transfer.transfer_to_target`
(what ``faceapp run`` runs) in a worker thread: every source shape and AU is transferred to
the conformed template and mapped onto the target. The panel lists the template's AUs (FACS
number, name, side); moving a slider sets the project's preview weight and the window shows
``neutral + sum_k w_k D_k`` on the target at once (:class:`faceapp.gui.timeline.Animator`).
Selecting a row selects that AU for the deviation colour map.
"""

from __future__ import annotations

import faceapp.gui  # noqa: F401
from PySide6.QtCore import Qt
from PySide6.QtWidgets import (QAbstractItemView, QHBoxLayout, QHeaderView, QLabel, QPushButton, QSlider,
                               QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget)

SLIDER_STEPS = 100
SIDE_NAMES = {"L": "left", "R": "right", "both": "both"}


def transfer_job(mesh, conformed, template, face_size: float):
    """Transfer every source shape and AU onto ``mesh`` (a worker-thread job); returns the TargetTransfer."""
    from faceapp.pipeline.transfer import transfer_to_target

    return transfer_to_target(mesh, conformed, template, face_size=face_size, quality=False)


def fused_note(openings) -> str:
    """One line about the target's fused openings ("mouth", "eye_L", ...), or ""."""
    if not openings:
        return ""
    names = " and ".join(OPENING_WORDS.get(name, name) for name in openings)
    one = len(openings) == 1
    it = "it" if one else "them"
    return (f"The target's {names} {'is' if one else 'are'} closed (one surface), so the shapes that open "
            f"{it} only stretch {it}; faceapp run --cut-openings cuts {it} open.")


OPENING_WORDS = {"mouth": "mouth", "eye_L": "left eye", "eye_R": "right eye"}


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
            transfer = self.window.transfer
            notes = [] if transfer is None else [transfer.folds_summary(), fused_note(transfer.fused_opening_names)]
            self.status.setText("\n".join([f"{n} shapes and AUs on the target. Move a slider to preview any "
                                           "combination; select a row for its deviation map."]
                                          + [note for note in notes if note]))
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
        if aspect in ("results", "expressions", "selection"):
            self.refresh()
