"""The Fit step: the registration's parameters, Run and Cancel, and the template deforming live.

The registration is :func:`faceapp.pipeline.register.register_target` (what ``faceapp
register`` runs), a generator driven in a worker thread: every iteration's
vertices arrive on the GUI thread and are written into the template overlay, so the viewport
shows the template fitting itself to the target iteration by iteration while the window stays
responsive. Cancel stops it at the next iteration. The parameter widgets edit the project's
:class:`faceapp.core.nonrigid.RegistrationOptions` (saved with the project).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

import faceapp.gui  # noqa: F401
from PySide6.QtCore import Qt, QTimer
from PySide6.QtWidgets import (QAbstractItemView, QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGroupBox,
                               QHBoxLayout, QHeaderView, QLabel, QProgressBar, QPushButton, QSpinBox, QTableWidget,
                               QTableWidgetItem, QVBoxLayout, QWidget)

from faceapp.gui.expression_panel import opening_names
from faceapp.pipeline.register import rest_expression_text
from faceapp.gui.workers import error_text, start_worker

#: the viewport shows the deforming template at most this often (seconds): every iteration
#: drawn would cost the fit more than its own computation under a software renderer
STEP_DRAW_INTERVAL = 0.2
#: ... and at most this share of the fit's time goes to drawing it: a frame that took longer to
#: draw (a large target under a software renderer) spaces the next ones out. Measured on nefertiti
#: (50k vertices, llvmpipe): every 0.2 s, 17 frames, the fit 4.5 s; every 0.5 s, 6 frames, 3.4 s;
#: not drawn, 2.7 s
STEP_DRAW_SHARE = 0.25
#: what each of two fits of an unsure head coverage fits, as the iteration label says it
FIT_EXTENT_NAMES = {"head": "whole head", "face": "face mask", "skin": "the skin alone, lashes, eyes and teeth left out"}

#: (option, label, minimum, maximum, step, decimals, tooltip) of the numeric option fields
NUMBER_FIELDS = (
    ("data_weight", "Data weight", 0.0, 1000.0, 0.1, 3, "weight a of each matched vertex"),
    ("bending_factor", "Bending factor", 0.0, 100.0, 0.5, 2, "the bending term's stiffness is this times the schedule's"),
    ("max_distance", "Max match distance", 0.001, 1.0, 0.005, 3, "matches farther than this fraction of the face size are dropped"),
    ("max_normal_angle", "Max normal angle", 1.0, 180.0, 5.0, 1, "matches whose normals differ by more (degrees) are dropped"),
    ("convergence", "Convergence", 1e-6, 0.1, 1e-4, 6, "a schedule step ends when the share of the vertices below moves less than this fraction of the face size"),
    ("convergence_quantile", "Converged share", 0.5, 1.0, 0.01, 2, "the share of the vertices that must have stopped for a step to end (1: every vertex)"),
    ("rigid_iterations", "Rigid iterations", 0, 100, 1, 0, "scaled-ICP rounds on the surface"),
    ("affine_iterations", "Affine iterations", 0, 100, 1, 0, "global affine rounds (0 skips the affine stage)"),
    ("affine_regularization", "Affine regularisation", 0.0, 10.0, 0.05, 3, "pull of the affine fit toward the similarity"),
    ("proposed_landmark_weight", "Proposed landmark wt", 0.01, 10.0, 0.05, 2, "proposed (not placed or confirmed) landmarks weigh this times their confidence squared"),
)


def results_of(registration):
    """The session's FitResults of a finished TargetRegistration."""
    from faceapp.session.project import FitResults

    result = registration.result
    return FitResults(conformed=np.asarray(result.dense), conformed_coarse=np.asarray(result.coarse),
                      template_errors=np.asarray(registration.template_errors),
                      covered=np.asarray(registration.covered), face_size=float(result.face_size),
                      target_errors=registration.target_errors, target_covered=registration.target_covered,
                      report=registration.report)


class ScheduleTable(QTableWidget):
    """Rows of (stiffness, landmark weight, iterations): one stiffness schedule."""

    def __init__(self, on_change):
        super().__init__(0, 3)
        self.setHorizontalHeaderLabels(["Stiffness", "Landmark wt", "Iterations"])
        self.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.Stretch)
        self.verticalHeader().setVisible(False)
        self.setSelectionBehavior(QAbstractItemView.SelectionBehavior.SelectRows)
        self.setMaximumHeight(150)
        self.verticalHeader().setDefaultSectionSize(22)
        self._on_change = on_change
        self._loading = False
        self.itemChanged.connect(self._changed)

    def set_schedule(self, schedule) -> None:
        self._loading = True
        try:
            self.setRowCount(len(schedule))
            for row, step in enumerate(schedule):
                for column, value in enumerate((step.stiffness, step.landmark_weight, step.max_iterations)):
                    item = QTableWidgetItem(f"{value:g}")
                    item.setTextAlignment(Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter)
                    self.setItem(row, column, item)
        finally:
            self._loading = False

    def schedule(self):
        """The rows as ScheduleSteps; ValueError names a bad cell."""
        from faceapp.core.nonrigid import ScheduleStep

        steps = []
        for row in range(self.rowCount()):
            values = []
            for column in range(3):
                text = self.item(row, column).text() if self.item(row, column) else ""
                try:
                    value = float(text)
                except ValueError:
                    raise ValueError(f"row {row + 1}: {text!r} is not a number") from None
                if value < 0:
                    raise ValueError(f"row {row + 1}: values must not be negative")
                values.append(value)
            steps.append(ScheduleStep(values[0], values[1], int(round(values[2]))))
        return tuple(steps)

    def _changed(self, _item) -> None:
        if not self._loading:
            self._on_change()


class FitPanel(QWidget):
    """The Fit step's controls (see the module docstring)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.project = window.project
        self.worker = None
        self.last_registration = self.last_results = None  # the last fit run here
        self.steps_seen = 0
        self._fit_number, self._steps_in_fit, self._fit_progress = 0, 0, 0.0
        self.frames_drawn = 0
        self._pending_step = None
        self._last_draw = 0.0
        self._draw_seconds = 0.0                              # how long the last frame took to draw
        self._loading = False
        self._editing = False
        self._outcome = ""  # how the last run ended when it did not finish ("Cancelled...")
        layout = QVBoxLayout(self)
        self.status = QLabel()
        self.status.setObjectName("fit-status")
        self.status.setWordWrap(True)
        layout.addWidget(self.status)
        run_row = QHBoxLayout()
        self.run_button = QPushButton("Run fit")
        self.run_button.setObjectName("fit-run")
        self.run_button.clicked.connect(self.run)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setObjectName("fit-cancel")
        self.cancel_button.clicked.connect(self.cancel)
        self.cancel_button.setEnabled(False)
        run_row.addWidget(self.run_button)
        run_row.addWidget(self.cancel_button)
        layout.addLayout(run_row)
        self.progress = QProgressBar()
        self.progress.setRange(0, 100)
        self.progress.setValue(0)
        self.progress.setFormat("%p%")
        layout.addWidget(self.progress)
        self.iteration_label = QLabel("")
        self.iteration_label.setObjectName("fit-iteration")
        layout.addWidget(self.iteration_label)

        box = QGroupBox("Parameters")
        form = QFormLayout(box)
        self.dense_check = self._option_box(form, "Fit the dense level after the coarse one")
        self.head_check = self._option_box(
            form, "Fit the whole head first (ears, jaw line and skull place the face's rim)",
            "The coarse stage's stiff steps fit the template's head level, then the face alone; off: the face "
            "mask only (e.g. for a face-only scan)")
        self.holes_check = self._option_box(
            form, "Match open eyes and mouth to the target's holes",
            "A target with holes at the eyes or mouth (a game or sculpted head) gets the template's lids and lips "
            "fitted onto their edges; off: the landmarks alone place them. Scans and point clouds have no such "
            "holes.")
        self.expression_check = self._option_box(
            form, "Fit a face that is not neutral from the template posed like it",
            "Parted lips, a smile or half-closed eyes are read off the landmarks and the template is posed like "
            "them before the fit (when they explain the landmarks well); off: always from the neutral template")
        self.smoothness = QComboBox()
        from faceapp.core.nonrigid import SMOOTHNESS_TERMS

        self.smoothness.addItems(list(SMOOTHNESS_TERMS))
        self.smoothness.setToolTip("bending: |L (x - x_rest)|^2 (default); membrane: edge differences; "
                                   "edge_length: the paper's term")
        self.smoothness.currentTextChanged.connect(self._from_widgets)
        form.addRow("Smoothness", self.smoothness)
        self.coarse_table = ScheduleTable(self._from_widgets)
        self.dense_table = ScheduleTable(self._from_widgets)
        form.addRow(QLabel("Coarse schedule (stiff to detailed)"))
        form.addRow(self.coarse_table)
        form.addRow(self._row_buttons(self.coarse_table))
        form.addRow(QLabel("Dense schedule"))
        form.addRow(self.dense_table)
        form.addRow(self._row_buttons(self.dense_table))
        self.numbers = {}
        for name, label, low, high, step, decimals, tip in NUMBER_FIELDS:
            box_widget = QSpinBox() if decimals == 0 else QDoubleSpinBox()
            if decimals:
                box_widget.setDecimals(decimals)
            box_widget.setRange(low, high)
            box_widget.setSingleStep(step)
            box_widget.setToolTip(tip)
            box_widget.valueChanged.connect(self._from_widgets)
            self.numbers[name] = box_widget
            form.addRow(label, box_widget)
        defaults = QPushButton("Reset to defaults")
        defaults.clicked.connect(self.reset_options)
        form.addRow(defaults)
        self.option_error = QLabel("")
        self.option_error.setStyleSheet("color: #ff6b3d")
        self.option_error.setWordWrap(True)
        form.addRow(self.option_error)
        layout.addWidget(box)
        self.summary = QLabel("")
        self.summary.setObjectName("fit-summary")
        self.summary.setWordWrap(True)
        self.summary.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        layout.addWidget(self.summary)
        layout.addStretch(1)
        self.project.changed.connect(self._on_project_changed)
        self.show_options()
        self.refresh()

    def _row_buttons(self, table) -> QWidget:
        row = QWidget()
        buttons = QHBoxLayout(row)
        buttons.setContentsMargins(0, 0, 0, 0)
        add = QPushButton("Add step")
        remove = QPushButton("Remove step")

        def add_row():
            schedule = list(table.schedule()) if table.rowCount() else []
            from faceapp.core.nonrigid import ScheduleStep

            last = schedule[-1] if schedule else ScheduleStep(1.0, 5.0, 10)
            table.set_schedule(schedule + [last])
            self._from_widgets()

        def remove_row():
            if table.rowCount():
                table.set_schedule(list(table.schedule())[:-1])
                self._from_widgets()

        add.clicked.connect(add_row)
        remove.clicked.connect(remove_row)
        buttons.addWidget(add)
        buttons.addWidget(remove)
        return row

    def _option_box(self, form, label: str, tip: str = "") -> QCheckBox:
        """A check box row of the parameters form that edits the options when toggled."""
        box = QCheckBox(label)
        if tip:
            box.setToolTip(tip)
        box.toggled.connect(self._from_widgets)
        form.addRow(box)
        return box

    # ------------------------------------------------------------------ options <-> widgets
    def show_options(self) -> None:
        options = self.project.options
        self._loading = True
        try:
            self.dense_check.setChecked(options.dense)
            self.head_check.setChecked(options.coarse_extent == "head")
            self.holes_check.setChecked(options.match_openings)
            self.expression_check.setChecked(options.expression_rest)
            self.smoothness.setCurrentText(options.smoothness)
            self.coarse_table.set_schedule(options.coarse_schedule)
            self.dense_table.set_schedule(options.dense_schedule)
            for name, box_widget in self.numbers.items():
                box_widget.setValue(getattr(options, name))
        finally:
            self._loading = False

    def _from_widgets(self, *_args) -> None:
        if self._loading:
            return
        values = {"dense": self.dense_check.isChecked(), "smoothness": self.smoothness.currentText(),
                  "coarse_extent": "head" if self.head_check.isChecked() else "face",
                  "match_openings": self.holes_check.isChecked(),
                  "expression_rest": self.expression_check.isChecked()}
        try:
            values["coarse_schedule"] = self.coarse_table.schedule()
            values["dense_schedule"] = self.dense_table.schedule()
            values.update({name: box_widget.value() for name, box_widget in self.numbers.items()})
            options = replace(self.project.options, **values)
        except ValueError as error:
            self.option_error.setText(str(error))
            return
        self.option_error.setText("")
        self._editing = True
        try:
            self.project.set_options(options)
        finally:
            self._editing = False

    def reset_options(self) -> None:
        from faceapp.core.nonrigid import RegistrationOptions

        self.project.set_options(RegistrationOptions())
        self.show_options()

    def _on_project_changed(self, aspect: str) -> None:
        if aspect == "options" and not self._editing:
            self.show_options()
        if aspect in ("landmarks", "target", "results", "options"):
            if aspect != "options" and not self.running:
                self._outcome = ""
            self.refresh()

    # ------------------------------------------------------------------ availability
    def blocker(self) -> str | None:
        """Why the fit cannot run now, or None."""
        window = self.window
        if window.template is None:
            return "The template resources are missing."
        if window.target is None:
            return "Open a target first."
        missing = window.project.landmarks.missing()
        if missing:
            return f"{len(missing)} landmark{'s' if len(missing) > 1 else ''} missing: " + ", ".join(missing[:4]) + \
                (" ..." if len(missing) > 4 else "")
        return None

    @property
    def running(self) -> bool:
        return self.worker is not None

    def refresh(self) -> None:
        reason = self.blocker()
        self.run_button.setEnabled(reason is None and not self.running)
        self.run_button.setToolTip(reason or "Fit the template to the target")
        if self.running:
            return
        if reason is not None:
            self.status.setText(reason)
        elif self._outcome:
            self.status.setText(self._outcome)
        elif self.project.results is not None:
            self.status.setText("Fitted. Run again after changing landmarks or parameters.")
        else:
            self.status.setText("Ready to fit: every landmark is placed." + self._expression_hint())
        self._show_summary()

    def _expression_hint(self) -> str:
        """" The face looks not neutral (...)": what the fit will start from, or ""."""
        from faceapp.pipeline.register import expected_rest_expression, shape_weights_text

        try:
            rest = expected_rest_expression(self.project.landmark_set(), self.window.template, self.project.options)
        except ValueError:              # landmarks the fit itself would refuse (it says why)
            return ""
        if rest is None or not rest.applied:
            return ""
        return (f" The face looks not neutral ({shape_weights_text(rest.weights)}): the fit starts from the "
                "template posed like it.")

    def _show_summary(self) -> None:
        results = self.project.results
        if results is None or not results.report:
            self.summary.setText("")
            return
        registration = results.report.get("registration", {})
        fit = registration.get("fit_error") or {}
        lines = [f"<b>Status: {registration.get('status', '?')}</b>"]
        if fit:
            lines.append(f"Fit error: mean {100 * fit.get('mean', 0):.2f}%, p95 {100 * fit.get('p95', 0):.2f}%, "
                         f"max {100 * fit.get('max', 0):.2f}% of face size")
        if "coverage" in registration:
            lines.append(f"Coverage: {100 * registration['coverage']:.0f}% of the template over the target")
        if registration.get("matched_openings"):
            lines.append(f"Matched onto the target's holes: the {opening_names(registration['matched_openings'])} "
                         "(their edges hold the template's lids and lips)")
        expression = rest_expression_text(registration)
        if expression:
            lines.append(expression[0].upper() + expression[1:])
        residuals = registration.get("landmark_residuals") or {}
        if residuals:
            lines.append(f"Landmark residual: mean {100 * residuals['mean']:.2f}%, worst {residuals['worst']}")
        if registration.get("failure"):
            lines.append(f"<span style='color:#ff6b3d'>{registration['failure']}</span>")
        for warning in registration.get("warnings", []):
            lines.append(f"<span style='color:#ffcc00'>warning: {warning}</span>")
        self.summary.setText("<br>".join(lines))

    # ------------------------------------------------------------------ running
    def total_iterations(self) -> int:
        options = self.project.options
        total = 2 + (1 if options.affine_iterations else 0)
        total += sum(s.max_iterations for s in options.coarse_schedule)
        if options.dense:
            total += sum(s.max_iterations for s in options.dense_schedule)
        return max(total, 1)

    def run(self) -> bool:
        """Start the registration in a worker; False (and the reason shown) when it cannot run."""
        reason = self.blocker()
        if reason is not None or self.running:
            self.status.setText(reason or "A fit is already running.")
            return False
        window = self.window
        landmarks = self.project.landmark_set()
        self.steps_seen = self.frames_drawn = 0
        self._fit_number, self._steps_in_fit, self._fit_progress = 0, 0, 0.0
        self._outcome = ""
        self._total = self.total_iterations()
        self.progress.setValue(0)
        self.status.setText("Fitting... (Cancel stops at the next iteration)")
        self.summary.setText("")
        window.set_template_mode("overlay")
        from faceapp.pipeline.register import register_target

        self.worker = start_worker(register_target, window.target, landmarks, self.project.options, window.template,
                                   surface=window.built_surface_index(),
                                   on_yield=self._on_step, on_return=self._on_done, on_error=self._on_error,
                                   on_abort=self._on_abort, on_finish=self._on_finish)
        self._job_target = window.target
        self.run_button.setEnabled(False)
        self.cancel_button.setEnabled(True)
        window.set_busy("fit", "Fitting the template")
        return True

    def cancel(self) -> None:
        """Stop the running fit at its next iteration."""
        if self.worker is not None:
            self.worker.quit()
            self.status.setText("Cancelling...")
            self.cancel_button.setEnabled(False)

    def _stale(self) -> bool:
        return self.window.closed or self.window.target is not self._job_target

    def _on_step(self, step) -> None:
        if self._stale():
            return
        self.steps_seen += 1
        fit = step.fit or (0, 1, "")
        if fit[0] != self._fit_number:           # a second fit (unsure head coverage) starts over
            self._fit_number, self._steps_in_fit = fit[0], 0
        self._steps_in_fit += 1
        # never back: the first steps can arrive before the run knows it will fit twice
        self._fit_progress = max(self._fit_progress,
                                 (fit[0] + min(1.0, self._steps_in_fit / self._total)) / fit[1])
        first = self._pending_step is None
        self._pending_step = step
        if first:  # draw only the newest step, at most every STEP_DRAW_INTERVAL (or STEP_DRAW_SHARE)
            interval = max(STEP_DRAW_INTERVAL, self._draw_seconds / STEP_DRAW_SHARE)
            wait = interval - (time.perf_counter() - self._last_draw)
            QTimer.singleShot(max(0, int(1000 * wait)), self._draw_pending)

    def _draw_pending(self) -> None:
        step, self._pending_step = self._pending_step, None
        if step is None or self._stale():
            return
        self._last_draw = time.perf_counter()
        self.window.scene.set_template_vertices(step.vertices, step.level)
        self._draw_seconds = time.perf_counter() - self._last_draw
        self.frames_drawn += 1
        self.progress.setValue(min(99, int(100 * self._fit_progress)))
        residual = "" if step.residual != step.residual else f", residual {100 * step.residual:.3f}% of face size"
        which = ""
        if step.fit is not None:
            number, count, extent = step.fit
            which = f"fit {number + 1} of {count} ({FIT_EXTENT_NAMES.get(extent, extent)}): "
        self.iteration_label.setText(f"{which}{step.stage} ({step.level}) iteration {step.iteration}{residual}")

    def _on_done(self, value) -> None:
        if self._stale():
            return
        registration = value
        self._pending_step = None
        results = results_of(registration)
        self.last_registration, self.last_results = registration, results
        self.project.set_results(results)
        self.progress.setValue(100)
        self.window.statusBar().showMessage(
            f"Fit {registration.status}: p95 {100 * registration.report['registration']['fit_error']['p95']:.2f}% "
            "of face size", 8000)
        self.window.on_fit_finished()

    def _on_error(self, error) -> None:
        if self._stale():
            return
        self._outcome = "The fit failed: " + error_text(error)
        self.status.setText(self._outcome)
        self.window.show_error("Fit failed", error_text(error))
        self.window.show_fit_or_placement()

    def _on_abort(self) -> None:
        if self._stale():
            return
        self._outcome = ("Cancelled: the last finished fit is kept." if self.project.results is not None
                         else "Cancelled.")
        self.status.setText(self._outcome)
        self.iteration_label.setText(self.iteration_label.text() + " (cancelled)")
        self.window.statusBar().showMessage("Fit cancelled", 5000)
        self.window.show_fit_or_placement()

    def _on_finish(self) -> None:
        self.worker = None
        self.cancel_button.setEnabled(False)
        if not self.window.closed:
            self.window.set_busy("fit", None)
            self.refresh()
