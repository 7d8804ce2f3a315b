"""The Colour maps step: fitting error and expression deviation, on the target or the template.

Maps (:data:`MAPS`):

- fitting error on the target: distance of each target vertex to the conformed template;
- fitting error on the template: distance of each conformed template vertex to the target
  (both from the fit, :class:`faceapp.session.project.FitResults`; uncovered vertices grey);
- deviation of the selected shape/AU on the target: ``|D_k|`` per target vertex (the
  transferred expression);
- deviation of the selected shape/AU on the source: ``|delta_k|`` on the source template, shown
  beside the target.

Units are a fraction of the face size (percent; the target's landmark diagonal, or the
template's own for the source) or the mesh's own units. The range is automatic (0 to the 99th
percentile) or typed in.
"""

from __future__ import annotations

import numpy as np

import faceapp.gui  # noqa: F401
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QHBoxLayout, QLabel, QVBoxLayout,
                               QWidget)

#: key -> (label, where it is drawn)
MAPS = {
    "none": ("No colour map", None),
    "fit_target": ("Fitting error on the target", "target"),
    "fit_template": ("Fitting error on the template", "template"),
    "deviation_target": ("Deviation of the selected shape/AU on the target", "target"),
    "deviation_source": ("Deviation of the selected shape/AU on the source", "template"),
}
UNITS = {"fraction": "% of face size", "mesh": "mesh units"}


def source_face_size(template) -> float:
    """The template's own face size (diagonal of its landmarks' bounding box, source units)."""
    points = template.dense.landmark_positions()
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


def auto_range(values: np.ndarray) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if not finite.size:
        return 0.0, 1.0
    high = float(np.percentile(finite, 99.0))
    return 0.0, high if high > 0 else float(finite.max()) or 1.0


class MapsPanel(QWidget):
    """Colour-map choice, shape/AU, units and range (see the module docstring)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.project = window.project
        self._updating = False
        self.values = None  # (n,) the shown map in display units
        layout = QVBoxLayout(self)
        form = QFormLayout()
        self.map_combo = QComboBox()
        self.map_combo.setObjectName("map-choice")
        for key, (label, _) in MAPS.items():
            self.map_combo.addItem(label, key)
        self.map_combo.currentIndexChanged.connect(lambda _i: self.apply())
        form.addRow("Map", self.map_combo)
        self.shape_combo = QComboBox()
        self.shape_combo.setObjectName("map-shape")
        self.shape_combo.currentTextChanged.connect(self._on_shape)
        form.addRow("Shape / AU", self.shape_combo)
        self.units_combo = QComboBox()
        for key, label in UNITS.items():
            self.units_combo.addItem(label, key)
        self.units_combo.currentIndexChanged.connect(lambda _i: self.apply())
        form.addRow("Units", self.units_combo)
        self.auto_check = QCheckBox("Automatic range (0 to the 99th percentile)")
        self.auto_check.setChecked(True)
        self.auto_check.toggled.connect(self._on_auto)
        form.addRow(self.auto_check)
        range_row = QHBoxLayout()
        self.low_box, self.high_box = QDoubleSpinBox(), QDoubleSpinBox()
        for box in (self.low_box, self.high_box):
            box.setDecimals(4)
            box.setRange(-1e9, 1e9)
            box.setEnabled(False)
            box.valueChanged.connect(self._on_range)
            range_row.addWidget(box)
        form.addRow("Range", range_row)
        layout.addLayout(form)
        self.info = QLabel("")
        self.info.setObjectName("map-info")
        self.info.setWordWrap(True)
        layout.addWidget(self.info)
        layout.addStretch(1)
        self.project.changed.connect(self._on_project_changed)
        self.fill_shapes()

    # ------------------------------------------------------------------ choices
    @property
    def current(self) -> str:
        return self.map_combo.currentData()

    def choose(self, key: str, units: str | None = None) -> None:
        """Select a map (and units) as the user would."""
        if units is not None:
            self.units_combo.setCurrentIndex(list(UNITS).index(units))
        self.map_combo.setCurrentIndex(list(MAPS).index(key))
        self.apply()

    def fill_shapes(self) -> None:
        template = self.window.template
        names = list(template.shape_names) + [e.key for e in template.aus] if template is not None else []
        self._updating = True
        try:
            self.shape_combo.clear()
            self.shape_combo.addItems(names)
            if self.project.selected in names:
                self.shape_combo.setCurrentText(self.project.selected)
        finally:
            self._updating = False

    def _on_shape(self, name: str) -> None:
        if not self._updating and name:
            self.project.select(name)

    def _on_project_changed(self, aspect: str) -> None:
        if aspect == "selection" and self.project.selected and self.shape_combo.currentText() != self.project.selected:
            self._updating = True
            try:
                self.shape_combo.setCurrentText(self.project.selected)
            finally:
                self._updating = False
        if aspect in ("results", "expressions", "target") or (aspect == "selection" and self.current.startswith("deviation")):
            if self.current != "none":
                self.apply()

    def _on_auto(self, checked: bool) -> None:
        for box in (self.low_box, self.high_box):
            box.setEnabled(not checked)
        self.apply()

    def _on_range(self, _value) -> None:
        if self._updating or self.auto_check.isChecked():
            return
        low, high = self.low_box.value(), self.high_box.value()
        if high > low:
            self.window.scene.set_map_range((low, high))

    def set_range(self, low: float, high: float) -> None:
        """A typed-in range (turns the automatic range off)."""
        self.auto_check.setChecked(False)
        self.low_box.setValue(low)
        self.high_box.setValue(high)
        self._on_range(None)

    # ------------------------------------------------------------------ values
    def blocker(self, key: str) -> str | None:
        window, results = self.window, self.project.results
        if key == "none":
            return None
        if window.template is None:
            return "The template resources are missing."
        if key.startswith("fit"):
            if results is None:
                return "Run the fit first."
            if key == "fit_target" and results.target_errors is None:
                return "A point cloud has no surface to measure the target's error on: use the template's."
            return None
        if not self.project.selected:
            return "Select a shape or AU."
        if key == "deviation_target" and self.project.expression_deltas is None:
            return "The expressions are not on the target yet (run the fit; the transfer follows)."
        return None

    def map_values(self, key: str) -> tuple[np.ndarray, float, str]:
        """(values (n,) in mesh units, face size in the same units, what it is) of a map."""
        results, template, window = self.project.results, self.window.template, self.window
        if key == "fit_target":
            values = np.where(results.target_covered, results.target_errors, np.nan)
            return window.values_on_shown_mesh(values), results.face_size, "target to template distance"
        if key == "fit_template":
            values = np.where(results.covered, results.template_errors, np.nan)
            return values, results.face_size, "template to target distance"
        name = self.project.selected
        if key == "deviation_target":
            index = self.project.expression_names.index(name)
            values = np.linalg.norm(self.project.expression_deltas[index], axis=1)
            return values, results.face_size if results is not None else window.target.mesh.diagonal, f"|{name}|"
        level = template.dense
        deviation = level.deviation(name) if name in level.shape_names else template.au_deviation(level, name)
        return np.linalg.norm(deviation, axis=1), source_face_size(template), f"|{name}| on the source"

    def apply(self) -> None:
        """Show the chosen map (or say why it cannot be shown)."""
        key = self.current
        window = self.window
        reason = self.blocker(key)
        if key == "none" or reason is not None:
            self.values = None
            window.scene.show_map(None)
            self.info.setText(reason or "")
            return
        where = MAPS[key][1]
        # template maps are drawn on the template beside the target (overlaid, the two surfaces
        # would hide each other): the conformed one for its fitting error, the source for deviations
        window.scene.beside_conformed = key == "fit_template"
        if where == "template":
            window.set_template_mode("beside", render=False)
        if key == "fit_template" and self.project.results is not None:
            window.scene.set_template_vertices(self.project.results.conformed, "dense", render=False)
        values, face_size, what = self.map_values(key)
        if where == "target" and (window.scene.target is None or len(values) != window.scene.target.n_vertices):
            return  # a map of another target (a project being opened): shown once it is
        units = self.units_combo.currentData()
        if units == "fraction":
            values = 100.0 * values / face_size
            unit_text = "% of face size"
        else:
            unit_text = "mesh units"
        self.values = values
        if self.auto_check.isChecked():
            low, high = auto_range(values)
            self._updating = True
            try:
                self.low_box.setValue(low)
                self.high_box.setValue(high)
            finally:
                self._updating = False
        else:
            low, high = self.low_box.value(), self.high_box.value()
            if high <= low:
                high = low + 1e-9
        from faceapp.gui.scene import DEVIATION_CMAP, MAP_CMAP

        window.scene.show_map(where, values, (low, high), title=unit_text,
                              cmap=DEVIATION_CMAP if key.startswith("deviation") else MAP_CMAP)
        finite = values[np.isfinite(values)]
        if finite.size:
            self.info.setText(f"{what}: mean {finite.mean():.4g}, p95 {np.percentile(finite, 95):.4g}, "
                              f"max {finite.max():.4g} {unit_text}"
                              + (f"; {np.count_nonzero(~np.isfinite(values))} vertices uncovered (grey)"
                                 if finite.size < values.size else ""))
