"""The curve editor: every AU curve of the current clip, with the selected one editable.

:class:`CurveCanvas` (QPainter) draws the clip's AU curves over its duration, the play head,
and for the selected AU five drag handles: onset and offset (time), peak (time and amplitude),
and the acceleration and deceleration handles on the rise and the fall (a third of the way
from onset and from offset; dragging one up or down makes the start or the stop more or less
abrupt). :class:`CurvePanel` (the Animate step) lists the clip's AUs, edits the six numbers of
the selected one, adds and removes AUs. Every edit is one undoable
:meth:`faceapp.session.project.Project.set_curve`; a drag previews locally and commits once on
release. Curves are :class:`faceapp.core.curves.AUCurve` (a :class:`MultiCurve` is edited
bump by bump); invalid values are refused with the curve module's own reason.

Acceleration handle: on the rise at ``u = 1/3`` the curve is ``amplitude * (7 + 12 a) / 27``
(:mod:`faceapp.core.curves`), so a handle height ``y`` gives ``a = (27 y / amplitude - 7) / 12``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

import faceapp.gui  # noqa: F401
from PySide6.QtCore import QPointF, QRectF, Qt, Signal
from PySide6.QtGui import QColor, QPainter, QPainterPath, QPen, QPixmap, QPolygonF
from PySide6.QtWidgets import (QComboBox, QDoubleSpinBox, QFormLayout, QHBoxLayout, QLabel, QListWidget,
                               QListWidgetItem, QPushButton, QSpinBox, QVBoxLayout, QWidget)

from faceapp.core.curves import CURVE_PARAMETERS, AUCurve, MultiCurve
from faceapp.errors import CurveError

PALETTE = ("#4cc3ff", "#ff8a4c", "#8ee66b", "#ff5fa2", "#c59bff", "#ffd84c", "#4cffd2", "#ff4c4c")
HANDLE_RADIUS = 5.0
HANDLE_PICK = 9.0
MARGIN = (36.0, 10.0, 10.0, 22.0)  # left, top, right, bottom
MIN_GAP = 0.02  # seconds kept between onset, peak and offset while dragging
PARAMETER_LABELS = {"onset": "Onset (s)", "peak": "Peak (s)", "offset": "Offset (s)", "amplitude": "Amplitude",
                    "acceleration": "Acceleration", "deceleration": "Deceleration"}


def bump_of(curve, index: int) -> AUCurve:
    return curve.bumps[min(index, len(curve.bumps) - 1)]


def with_bump(curve, index: int, bump: AUCurve):
    """The curve with bump ``index`` replaced (CurveError when a multi-bump sum exceeds 1)."""
    if isinstance(curve, AUCurve):
        return bump
    bumps = list(curve.bumps)
    bumps[index] = bump
    return MultiCurve(tuple(bumps))


def dragged_bump(bump: AUCurve, handle: str, t: float, y: float, duration: float) -> AUCurve:
    """The bump after dragging ``handle`` to time ``t`` and weight ``y`` (kept valid)."""
    values = bump.to_dict()
    if handle == "onset":
        values["onset"] = float(np.clip(t, 0.0, bump.peak - MIN_GAP))
    elif handle == "peak":
        values["peak"] = float(np.clip(t, bump.onset + MIN_GAP, bump.offset - MIN_GAP))
        values["amplitude"] = float(np.clip(y, 0.0, 1.0))
    elif handle == "offset":
        values["offset"] = float(np.clip(t, bump.peak + MIN_GAP, max(duration * 2.0, bump.peak + 1.0)))
    elif handle in ("acceleration", "deceleration"):
        amplitude = max(bump.amplitude, 1e-6)
        values[handle] = float(np.clip((27.0 * y / amplitude - 7.0) / 12.0, 0.0, 1.0))
    return AUCurve(**values)


def handle_points(bump: AUCurve) -> dict[str, tuple[float, float]]:
    """(time, weight) of each drag handle of a bump."""
    rise, fall = bump.peak - bump.onset, bump.offset - bump.peak
    a, d, amplitude = bump.acceleration, bump.deceleration, bump.amplitude
    return {"onset": (bump.onset, 0.0), "peak": (bump.peak, amplitude), "offset": (bump.offset, 0.0),
            "acceleration": (bump.onset + rise / 3.0, amplitude * (7.0 + 12.0 * a) / 27.0),
            "deceleration": (bump.offset - fall / 3.0, amplitude * (7.0 + 12.0 * d) / 27.0)}


class CurveCanvas(QWidget):
    """The clip's curves and the selected one's handles (see the module docstring)."""

    status = Signal(str)

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.project = window.project
        self.bump = 0
        self._drag = None  # handle name
        self._preview = None  # the curve being dragged, not yet committed
        self._static = None  # QPixmap of the grid and curves, redrawn when _static_key changes
        self._static_key = None
        self.setMinimumHeight(140)
        self.setMouseTracking(True)
        self.setObjectName("curve-canvas")
        self.project.changed.connect(self._on_project_changed)
        window.timeline.frame_changed.connect(lambda _frame: self.update())

    # ------------------------------------------------------------------ geometry
    @property
    def clip(self):
        return self.project.clips.get(self.project.current_clip or "")

    def duration(self) -> float:
        clip = self.clip
        if clip is None:
            return 1.0
        latest = max((c.offset for c in clip.curves.values()), default=0.0)
        return max(clip.duration, latest)

    def _plot_rect(self) -> QRectF:
        left, top, right, bottom = MARGIN
        return QRectF(left, top, max(self.width() - left - right, 10.0), max(self.height() - top - bottom, 10.0))

    def to_widget(self, t: float, y: float) -> QPointF:
        rect = self._plot_rect()
        return QPointF(rect.left() + rect.width() * t / self.duration(), rect.bottom() - rect.height() * y)

    def from_widget(self, point: QPointF) -> tuple[float, float]:
        rect = self._plot_rect()
        return ((point.x() - rect.left()) / rect.width() * self.duration(),
                (rect.bottom() - point.y()) / rect.height())

    def selected_curve(self):
        clip = self.clip
        if clip is None or self.project.selected not in clip.curves:
            return None
        return self._preview if self._preview is not None else clip.curves[self.project.selected]

    def handle_positions(self) -> dict[str, QPointF]:
        """Widget positions of the selected curve's handles ({} when no AU of the clip is selected)."""
        curve = self.selected_curve()
        if curve is None:
            return {}
        return {name: self.to_widget(t, y) for name, (t, y) in handle_points(bump_of(curve, self.bump)).items()}

    # ------------------------------------------------------------------ drawing
    def paintEvent(self, _event) -> None:  # noqa: N802
        # the grid and the curves change only with the clip, the selection, a drag or the size: they
        # are drawn once into a pixmap, so a timeline frame repaints the play head and the handles only
        clip = self.clip
        key = (id(clip), tuple(clip.curves.items()) if clip is not None else None, self.project.selected,
               self._preview, self.width(), self.height(), self.devicePixelRatioF())
        if key != self._static_key or self._static is None:
            self._static = self._draw_static(clip)
            self._static_key = key
        painter = QPainter(self)
        painter.drawPixmap(0, 0, self._static)
        if clip is None:
            painter.end()
            return
        painter.setRenderHint(QPainter.RenderHint.Antialiasing)
        # play head
        playhead = self.window.timeline.time
        painter.setPen(QPen(QColor("#ffffff"), 1, Qt.PenStyle.DashLine))
        painter.drawLine(self.to_widget(playhead, 0), self.to_widget(playhead, 1))
        # handles
        for name, point in self.handle_positions().items():
            painter.setPen(QPen(QColor("#ffffff"), 1.5))
            painter.setBrush(QColor("#ffcc00") if name == self._drag else QColor("#2b3038"))
            if name in ("acceleration", "deceleration"):
                painter.drawRect(QRectF(point.x() - HANDLE_RADIUS, point.y() - HANDLE_RADIUS,
                                        2 * HANDLE_RADIUS, 2 * HANDLE_RADIUS))
            else:
                painter.drawEllipse(point, HANDLE_RADIUS, HANDLE_RADIUS)
        painter.end()

    def _draw_static(self, clip) -> QPixmap:
        """The background, grid, axis labels and every curve of ``clip`` at the widget's size."""
        ratio = self.devicePixelRatioF()
        pixmap = QPixmap(max(1, round(self.width() * ratio)), max(1, round(self.height() * ratio)))
        pixmap.setDevicePixelRatio(ratio)
        painter = QPainter(pixmap)
        painter.setRenderHint(QPainter.RenderHint.Antialiasing)
        painter.fillRect(self.rect(), QColor("#1f2329"))
        rect = self._plot_rect()
        painter.setPen(QPen(QColor("#3a414c"), 1))
        for y in (0.0, 0.25, 0.5, 0.75, 1.0):
            a, b = self.to_widget(0, y), self.to_widget(self.duration(), y)
            painter.drawLine(a, b)
        painter.setPen(QColor("#9aa3ad"))
        for y in (0.0, 0.5, 1.0):
            painter.drawText(QRectF(0, self.to_widget(0, y).y() - 8, MARGIN[0] - 4, 16),
                             Qt.AlignmentFlag.AlignRight | Qt.AlignmentFlag.AlignVCenter, f"{y:g}")
        step = 0.25 if self.duration() <= 2.5 else 0.5
        for t in np.arange(0.0, self.duration() + 1e-9, step):
            x = self.to_widget(t, 0).x()
            painter.drawText(QRectF(x - 20, rect.bottom() + 3, 40, 16), Qt.AlignmentFlag.AlignCenter, f"{t:g}s")
        if clip is None:
            painter.drawText(rect, Qt.AlignmentFlag.AlignCenter, "No clip")
            painter.end()
            return pixmap
        duration = self.duration()
        times = np.linspace(0.0, duration, max(int(rect.width()), 2))
        xs = rect.left() + rect.width() * times / duration
        for i, (key, curve) in enumerate(clip.curves.items()):
            if key == self.project.selected and self._preview is not None:
                curve = self._preview
            selected = key == self.project.selected
            colour = QColor(PALETTE[i % len(PALETTE)])
            ys = rect.bottom() - rect.height() * np.asarray(curve.sample(times), dtype=np.float64)
            path = QPainterPath()
            path.addPolygon(QPolygonF([QPointF(x, y) for x, y in zip(xs.tolist(), ys.tolist())]))
            painter.setPen(QPen(colour, 2.6 if selected else 1.3))
            painter.drawPath(path)
            label_at = self.to_widget(curve.peak, curve.maximum)
            painter.drawText(QPointF(label_at.x() + 4, max(label_at.y() - 4, 10)), key)
        painter.end()
        return pixmap

    # ------------------------------------------------------------------ mouse
    def _handle_at(self, point: QPointF) -> str | None:
        best, distance = None, HANDLE_PICK
        for name, position in self.handle_positions().items():
            d = float(np.hypot(position.x() - point.x(), position.y() - point.y()))
            if d <= distance:
                best, distance = name, d
        return best

    def mousePressEvent(self, event) -> None:  # noqa: N802
        if event.button() != Qt.MouseButton.LeftButton:
            return
        handle = self._handle_at(event.position())
        if handle is not None:
            self._drag = handle
            self._preview = self.selected_curve()
            self.update()
            return
        t, _ = self.from_widget(event.position())  # click elsewhere: move the play head
        self.window.display = "clip"
        self.window.timeline.set_time(max(t, 0.0))

    def mouseMoveEvent(self, event) -> None:  # noqa: N802
        if self._drag is None:
            handle = self._handle_at(event.position())
            self.setCursor(Qt.CursorShape.SizeAllCursor if handle else Qt.CursorShape.ArrowCursor)
            return
        t, y = self.from_widget(event.position())
        curve = self._preview
        try:
            bump = dragged_bump(bump_of(curve, self.bump), self._drag, t, y, self.duration())
            self._preview = with_bump(curve, self.bump, bump)
        except CurveError as error:
            self.status.emit(str(error))
        self.update()

    def mouseReleaseEvent(self, event) -> None:  # noqa: N802
        if self._drag is None or event.button() != Qt.MouseButton.LeftButton:
            return
        curve, self._preview, self._drag = self._preview, None, None
        clip = self.clip
        if clip is not None and curve is not None and self.project.selected in clip.curves:
            self.project.set_curve(clip.name, self.project.selected, curve)
        self.update()

    def _on_project_changed(self, aspect: str) -> None:
        if aspect in ("clips", "selection"):
            self.update()


class CurvePanel(QWidget):
    """The Animate step: the clip's AUs, the selected curve's six numbers, add/remove AUs."""

    def __init__(self, window, canvas: CurveCanvas):
        super().__init__()
        self.window = window
        self.project = window.project
        self.canvas = canvas
        self._updating = False
        layout = QVBoxLayout(self)
        self.clip_label = QLabel()
        self.clip_label.setWordWrap(True)
        layout.addWidget(self.clip_label)
        self.au_list = QListWidget()
        self.au_list.setObjectName("clip-au-list")
        self.au_list.currentItemChanged.connect(self._on_au_chosen)
        layout.addWidget(self.au_list, 1)
        form = QFormLayout()
        self.bump_box = QSpinBox()
        self.bump_box.setMinimum(1)
        self.bump_box.valueChanged.connect(self._on_bump)
        form.addRow("Bump", self.bump_box)
        self.fields: dict[str, QDoubleSpinBox] = {}
        for name in CURVE_PARAMETERS:
            box = QDoubleSpinBox()
            box.setDecimals(3)
            box.setSingleStep(0.01 if name in ("onset", "peak", "offset") else 0.05)
            box.setRange(0.0, 60.0 if name in ("onset", "peak", "offset") else 1.0)
            box.setObjectName(f"curve-{name}")
            box.editingFinished.connect(lambda name=name: self._on_number(name))
            self.fields[name] = box
            form.addRow(PARAMETER_LABELS[name], box)
        layout.addLayout(form)
        self.error = QLabel("")
        self.error.setStyleSheet("color: #ff6b3d")
        self.error.setWordWrap(True)
        layout.addWidget(self.error)
        canvas.status.connect(self.error.setText)
        add_row = QHBoxLayout()
        self.add_combo = QComboBox()
        self.add_combo.setToolTip("An AU to add to this clip")
        add = QPushButton("Add AU")
        add.clicked.connect(self.add_au)
        remove = QPushButton("Remove AU")
        remove.clicked.connect(self.remove_au)
        add_row.addWidget(self.add_combo, 1)
        add_row.addWidget(add)
        add_row.addWidget(remove)
        layout.addLayout(add_row)
        hint = QLabel("Drag the handles in the curve view under the timeline: circles move onset, peak "
                      "and offset; squares set acceleration and deceleration. Ctrl+Z undoes an edit.")
        hint.setWordWrap(True)
        layout.addWidget(hint)
        self.project.changed.connect(self._on_project_changed)
        self.refresh()

    def refresh(self) -> None:
        clip = self.canvas.clip
        self._updating = True
        try:
            self.au_list.clear()
            self.add_combo.clear()
            if clip is None:
                self.clip_label.setText("No clip: pick an emotion in the timeline.")
                return
            self.clip_label.setText(f"<b>{clip.name}</b>: {clip.frames} frames at {clip.fps:g} fps"
                                    + (f"<br>{clip.description}" if clip.description else ""))
            for key, curve in clip.curves.items():
                item = QListWidgetItem(key + ("  (multi-bump)" if isinstance(curve, MultiCurve) else ""))
                item.setData(Qt.ItemDataRole.UserRole, key)
                self.au_list.addItem(item)
            keys = list(clip.curves)
            if self.project.selected in keys:
                self.au_list.setCurrentRow(keys.index(self.project.selected))
            known = [entry.key for entry in self.window.template.aus] if self.window.template is not None else []
            self.add_combo.addItems([k for k in known if k not in clip.curves])
            curve = self.canvas.selected_curve()
            for box in self.fields.values():
                box.setEnabled(curve is not None)
            if curve is not None:
                self.bump_box.setMaximum(len(curve.bumps))
                self.bump_box.setValue(self.canvas.bump + 1)
                bump = bump_of(curve, self.canvas.bump)
                for name, box in self.fields.items():
                    box.setValue(getattr(bump, name))
            self.bump_box.setEnabled(curve is not None and len(curve.bumps) > 1)
        finally:
            self._updating = False

    def _on_au_chosen(self, item, _previous) -> None:
        if self._updating or item is None:
            return
        self.canvas.bump = 0
        self.project.select(item.data(Qt.ItemDataRole.UserRole))

    def _on_bump(self, value: int) -> None:
        if self._updating:
            return
        self.canvas.bump = value - 1
        self.refresh()
        self.canvas.update()

    def set_parameter(self, name: str, value: float) -> bool:
        """Set one parameter of the selected curve (as typing it would); False with the reason shown if invalid."""
        clip, curve = self.canvas.clip, self.canvas.selected_curve()
        if clip is None or curve is None:
            return False
        try:
            bump = replace(bump_of(curve, self.canvas.bump), **{name: float(value)})
            new = with_bump(curve, self.canvas.bump, bump)
        except CurveError as error:
            self.error.setText(str(error))
            self.refresh()
            return False
        self.error.setText("")
        self.project.set_curve(clip.name, self.project.selected, new)
        return True

    def _on_number(self, name: str) -> None:
        if self._updating:
            return
        curve = self.canvas.selected_curve()
        if curve is not None and abs(getattr(bump_of(curve, self.canvas.bump), name) - self.fields[name].value()) > 1e-9:
            self.set_parameter(name, self.fields[name].value())

    def add_au(self) -> None:
        clip, key = self.canvas.clip, self.add_combo.currentText()
        if clip is None or not key:
            return
        self.project.set_curve(clip.name, key, AUCurve(0.1, 0.4, min(1.0, clip.duration), 0.5, 0.5, 0.5))
        self.project.select(key)

    def remove_au(self) -> None:
        clip = self.canvas.clip
        if clip is not None and self.project.selected in clip.curves and len(clip.curves) > 1:
            self.project.set_curve(clip.name, self.project.selected, None)

    def _on_project_changed(self, aspect: str) -> None:
        if aspect in ("clips", "selection"):
            self.refresh()
