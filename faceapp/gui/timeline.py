"""The timeline along the bottom: play/pause, loop, the emotion picker and a throttled scrubber.

The state is the session's :class:`faceapp.session.timeline.Timeline`; this widget shows it
and writes user input back. Drawing a frame is :class:`Animator` (the indirect evaluation of
:class:`faceapp.core.animation.BlendshapeEvaluator` with the clip's weights from
:func:`faceapp.pipeline.export.clip_shape_weights`, the same the exports use), throttled by
:class:`Throttle` so dragging the scrubber over a 50k-vertex target draws the newest frame at
most once per interval instead of queueing one render per slider step. While the scrubber is
held or the clip plays, frames draw the target's playback proxy
(:func:`faceapp.session.timeline.playback_proxy`: the same shapes on a subset of its vertices);
releasing the scrubber or pausing draws the frame at full resolution.
"""

from __future__ import annotations

import time

import numpy as np

import faceapp.gui  # noqa: F401
from PySide6.QtCore import QElapsedTimer, QObject, Qt, QTimer
from PySide6.QtWidgets import QCheckBox, QComboBox, QHBoxLayout, QLabel, QPushButton, QSlider, QWidget

#: scrubbing draws at most one frame per this many milliseconds
SCRUB_INTERVAL_MS = 15
#: playback timer period (the drawn frame follows wall-clock time)
PLAY_INTERVAL_MS = 10


class Throttle(QObject):
    """Calls ``function()`` at most once per ``interval_ms``; requests in between coalesce into one."""

    def __init__(self, function, interval_ms: int = SCRUB_INTERVAL_MS, parent=None):
        super().__init__(parent)
        self._function = function
        self._interval = interval_ms
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._fire)
        self._last = -1e9
        self.calls = 0

    def request(self) -> None:
        if self._timer.isActive():
            return
        wait = self._interval - (time.perf_counter() - self._last) * 1000.0
        self._timer.start(max(0, int(wait)))

    def _fire(self) -> None:
        self._last = time.perf_counter()
        self.calls += 1
        self._function()


class Animator:
    """Target frames from weights: previews ({key: weight}) and clip frames.

    target_vertices : (N, 3) float  the target neutral
    names           : (k,) the transferred shape and AU names
    deltas          : (k, N, 3) float32 their target deltas
    """

    def __init__(self, target_vertices, names, deltas, proxy=None):
        from faceapp.core.animation import BlendshapeEvaluator

        self.names = tuple(names)
        self.index = {name: i for i, name in enumerate(self.names)}
        self.evaluator = BlendshapeEvaluator(target_vertices, deltas)
        self.buffer = np.empty_like(self.evaluator.neutral)
        self._clips: dict[str, tuple[object, np.ndarray]] = {}
        #: the :class:`faceapp.session.timeline.PlaybackProxy` drawn while scrubbing/playing (or None)
        self.proxy = proxy
        self.proxy_evaluator = self.proxy_buffer = None
        if proxy is not None:
            self.proxy_evaluator = BlendshapeEvaluator(proxy.restrict(np.asarray(target_vertices)),
                                                       proxy.restrict(np.asarray(deltas)))
            self.proxy_buffer = np.empty_like(self.proxy_evaluator.neutral)

    def weights_of(self, preview: dict) -> np.ndarray:
        """(k,) float32 shape weights of {shape or AU key: weight}."""
        weights = np.zeros(len(self.names), np.float32)
        for key, weight in preview.items():
            if key in self.index:
                weights[self.index[key]] = weight
        return weights

    def preview_frame(self, preview: dict) -> np.ndarray:
        """(N, 3) float32 (a shared buffer): the target with the preview weights."""
        return self.evaluator.frame(self.weights_of(preview), out=self.buffer)

    def clip_weights(self, clip) -> np.ndarray:
        """(f, k) float shape weights of every frame of ``clip`` (cached per clip object)."""
        cached = self._clips.get(clip.name)
        if cached is not None and cached[0] is clip:
            return cached[1]
        from faceapp.pipeline.export import clip_shape_weights

        _, weights = clip_shape_weights(clip, self.names)
        self._clips[clip.name] = (clip, weights)
        return weights

    def clip_frame(self, clip, frame: int, proxy: bool = False) -> np.ndarray:
        """(N, 3) float32 (a shared buffer): frame ``frame`` of ``clip`` on the target; with
        ``proxy`` (and a proxy present) (m, 3) float32 on the proxy's vertices only."""
        weights = self.clip_weights(clip)
        frame = int(min(max(frame, 0), len(weights) - 1))
        if proxy and self.proxy_evaluator is not None:
            return self.proxy_evaluator.frame(weights[frame], out=self.proxy_buffer)
        return self.evaluator.frame(weights[frame], out=self.buffer)


def playback_job(mesh, conformed, template, face_size: float, settings=None, rest=None):
    """Worker job after a fit: (TargetTransfer of every shape and AU, OpeningCut whose mesh they
    are on: ``mesh`` or its cut copy, PlaybackProxy of that mesh or None); ``settings``: the
    project's TransferSettings; ``rest``: the fit's ``rest_expression``."""
    from faceapp.gui.expression_panel import transfer_job
    from faceapp.session.timeline import playback_proxy

    transfer, opened = transfer_job(mesh, conformed, template, face_size, settings, rest)
    shown = opened.mesh
    proxy = playback_proxy(shown.vertices, None if shown.is_points else shown.triangles)
    return transfer, opened, proxy


class TimelineBar(QWidget):
    """Play/pause, loop, clip picker, scrubber and frame read-out (see the module docstring)."""

    def __init__(self, window):
        super().__init__()
        self.window = window
        self.timeline = window.timeline
        self.project = window.project
        self._updating = False
        layout = QHBoxLayout(self)
        layout.setContentsMargins(6, 2, 6, 2)
        self.play_button = QPushButton("Play")
        self.play_button.setObjectName("timeline-play")
        self.play_button.setToolTip("Play or pause the clip (Space)")
        self.play_button.clicked.connect(self.timeline.toggle)
        layout.addWidget(self.play_button)
        self.loop_check = QCheckBox("Loop")
        self.loop_check.setChecked(self.timeline.loop)
        self.loop_check.toggled.connect(self._on_loop)
        layout.addWidget(self.loop_check)
        self.clip_combo = QComboBox()
        self.clip_combo.setObjectName("emotion-picker")
        self.clip_combo.setToolTip("The emotion (clip) to play and edit")
        self.clip_combo.currentTextChanged.connect(self._on_clip_chosen)
        layout.addWidget(self.clip_combo)
        self.scrubber = QSlider(Qt.Orientation.Horizontal)
        self.scrubber.setObjectName("timeline-scrubber")
        self.scrubber.setRange(0, self.timeline.frames - 1)
        self.scrubber.valueChanged.connect(self._on_scrub)
        self.scrubber.sliderReleased.connect(self._on_released)
        layout.addWidget(self.scrubber, 1)
        self.frame_label = QLabel()
        self.frame_label.setMinimumWidth(150)
        layout.addWidget(self.frame_label)
        self.throttle = Throttle(self._draw, parent=self)
        self._clock = QElapsedTimer()
        self._play_timer = QTimer(self)
        self._play_timer.setInterval(PLAY_INTERVAL_MS)
        self._play_timer.timeout.connect(self._tick)
        self.timeline.frame_changed.connect(self._on_frame)
        self.timeline.playing_changed.connect(self._on_playing)
        self.timeline.timing_changed.connect(self._on_timing)
        self.project.changed.connect(self._on_project_changed)
        self.fill_clips()
        self._show_frame()

    # ------------------------------------------------------------------ clips
    def fill_clips(self) -> None:
        self._updating = True
        try:
            self.clip_combo.clear()
            self.clip_combo.addItems(list(self.project.clips))
            if self.project.current_clip:
                self.clip_combo.setCurrentText(self.project.current_clip)
        finally:
            self._updating = False
        self._apply_clip_timing()

    def _apply_clip_timing(self) -> None:
        clip = self.project.clips.get(self.project.current_clip or "")
        if clip is not None:
            self.timeline.set_timing(clip.fps, clip.frames)

    def _on_clip_chosen(self, name: str) -> None:
        if self._updating or not name:
            return
        self.project.set_current_clip(name)
        self._apply_clip_timing()
        self.window.show_clip_frame()

    def _on_project_changed(self, aspect: str) -> None:
        if aspect == "clips" or (aspect == "selection" and self.clip_combo.currentText() != self.project.current_clip):
            names = [self.clip_combo.itemText(i) for i in range(self.clip_combo.count())]
            if names != list(self.project.clips) or self.clip_combo.currentText() != self.project.current_clip:
                self.fill_clips()
            else:
                self._apply_clip_timing()
            if aspect == "clips" and self.window.display == "clip":
                self.throttle.request()

    # ------------------------------------------------------------------ timeline -> widgets
    def _on_timing(self) -> None:
        self._updating = True
        try:
            self.scrubber.setRange(0, self.timeline.frames - 1)
        finally:
            self._updating = False
        self._show_frame()

    def _on_frame(self, frame: int) -> None:
        self._updating = True
        try:
            self.scrubber.setValue(frame)
        finally:
            self._updating = False
        self._show_frame()
        self.project.frame = frame
        self.throttle.request()

    def _on_playing(self, playing: bool) -> None:
        self.play_button.setText("Pause" if playing else "Play")
        if playing:
            self.window.display = "clip"
            self._clock.start()
            self._play_timer.start()
        else:
            self._play_timer.stop()
            self.throttle.request()  # the paused frame at full resolution

    def _show_frame(self) -> None:
        t = self.timeline
        self.frame_label.setText(f"frame {t.frame + 1} / {t.frames}   {t.time:.3f} s")

    # ------------------------------------------------------------------ widgets -> timeline
    def _on_scrub(self, value: int) -> None:
        if self._updating:
            return
        self.window.display = "clip"
        self.timeline.set_frame(value)

    def _on_loop(self, checked: bool) -> None:
        self.timeline.loop = checked

    def _tick(self) -> None:
        elapsed = self._clock.restart() / 1000.0
        self.timeline.advance(elapsed)

    @property
    def moving(self) -> bool:
        """Whether the play head moves fast (scrubber held or playing): frames draw the proxy."""
        return self.scrubber.isSliderDown() or self.timeline.playing

    def _on_released(self) -> None:
        if self.window.display == "clip":
            self.throttle.request()  # the frame under the released scrubber at full resolution

    def _draw(self) -> None:
        if self.window.display == "clip":
            self.window.show_clip_frame(proxy=self.moving)

    def stop(self) -> None:
        self._play_timer.stop()
        self.timeline.pause()
