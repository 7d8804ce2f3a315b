"""Timeline state: which frame of a clip is shown, whether it plays, whether it loops (no Qt).

The GUI drives playback with a timer that calls :meth:`Timeline.advance` with the wall-clock
time elapsed, so playback keeps real time whatever the drawing costs (frames are skipped, not
slowed down); the scrubber and the arrow keys call :meth:`Timeline.set_frame` /
:meth:`Timeline.step`. Listeners get ``frame_changed(frame)`` and ``playing_changed(playing)``.

Frame ``i`` (0-based) is at ``t = i / fps``, as in :class:`faceapp.core.curves.Clip`.
"""

from __future__ import annotations

import math

from psygnal import Signal

from faceapp.core.curves import DEFAULT_FPS, DEFAULT_FRAMES


class Timeline:
    """Current frame, playing and loop state of a clip of ``frames`` frames at ``fps``."""

    frame_changed = Signal(int)
    playing_changed = Signal(bool)
    timing_changed = Signal()

    def __init__(self, fps: float = DEFAULT_FPS, frames: int = DEFAULT_FRAMES, loop: bool = True):
        self._fps, self._frames = self._checked(fps, frames)
        self._position = 0.0  # seconds, continuous while playing
        self._frame = 0
        self._playing = False
        self.loop = bool(loop)

    @staticmethod
    def _checked(fps, frames) -> tuple[float, int]:
        fps = float(fps)
        if not math.isfinite(fps) or fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if isinstance(frames, bool) or int(frames) != frames or frames < 1:
            raise ValueError(f"the frame count must be a positive integer, got {frames!r}")
        return fps, int(frames)

    # ------------------------------------------------------------------ queries
    @property
    def fps(self) -> float:
        return self._fps

    @property
    def frames(self) -> int:
        return self._frames

    @property
    def frame(self) -> int:
        return self._frame

    @property
    def time(self) -> float:
        """Seconds from the clip start of the current frame."""
        return self._frame / self._fps

    @property
    def duration(self) -> float:
        return self._frames / self._fps

    @property
    def playing(self) -> bool:
        return self._playing

    # ------------------------------------------------------------------ edits
    def set_timing(self, fps: float, frames: int) -> None:
        """Another clip's timing; the current frame is kept when it still exists."""
        fps, frames = self._checked(fps, frames)
        if (fps, frames) == (self._fps, self._frames):
            return
        self._fps, self._frames = fps, frames
        self.timing_changed.emit()
        self.set_frame(min(self._frame, frames - 1))

    def set_frame(self, frame: int) -> None:
        """Show ``frame`` (clamped to the clip)."""
        frame = int(min(max(int(frame), 0), self._frames - 1))
        self._position = frame / self._fps
        if frame != self._frame:
            self._frame = frame
            self.frame_changed.emit(frame)

    def set_time(self, seconds: float) -> None:
        """Show the frame at ``seconds`` (the last frame at or before it)."""
        self.set_frame(math.floor(float(seconds) * self._fps + 1e-9))

    def step(self, count: int = 1) -> None:
        """Move ``count`` frames (negative: back); wraps around when looping, else stops at the ends."""
        target = self._frame + int(count)
        if self.loop:
            target %= self._frames
        self.set_frame(target)

    def play(self) -> None:
        if not self._playing:
            if not self.loop and self._frame == self._frames - 1:
                self.set_frame(0)  # play again from the start
            self._playing = True
            self.playing_changed.emit(True)

    def pause(self) -> None:
        if self._playing:
            self._playing = False
            self._position = self._frame / self._fps
            self.playing_changed.emit(False)

    def toggle(self) -> None:
        """Play or pause (the Space key)."""
        self.pause() if self._playing else self.play()

    def advance(self, seconds: float) -> bool:
        """While playing, move the play head by ``seconds`` of wall-clock time.

        Looping wraps at the end; otherwise playback stops on the last frame. Returns whether the
        frame changed.
        """
        if not self._playing or seconds <= 0:
            return False
        before = self._frame
        position = self._position + float(seconds)
        if position >= self.duration:
            if self.loop:
                position %= self.duration
            else:
                position = (self._frames - 1) / self._fps
        frame = min(math.floor(position * self._fps + 1e-9), self._frames - 1)
        if frame != self._frame:
            self._frame = frame
            self.frame_changed.emit(frame)
        self._position = position
        if not self.loop and frame == self._frames - 1 and position >= (self._frames - 1) / self._fps:
            self.pause()
        return frame != before
