"""Timeline state: which frame of a clip is shown, whether it plays, whether it loops (no Qt).

The GUI drives playback with a timer that calls :meth:`Timeline.advance` with the wall-clock
time elapsed, so playback keeps real time whatever the drawing costs (frames are skipped, not
slowed down); the scrubber and the arrow keys call :meth:`Timeline.set_frame` /
:meth:`Timeline.step`. Listeners get ``frame_changed(frame)`` and ``playing_changed(playing)``.

Frame ``i`` (0-based) is at ``t = i / fps``, as in :class:`faceapp.core.curves.Clip`.

While the play head moves fast (the scrubber dragged, playback running) a viewer may draw a
:class:`PlaybackProxy` instead of the whole target: :func:`playback_proxy` picks a subset of the
target's vertices (those nearest to a quadric decimation of its surface) with triangles over
them, so a proxy frame is the target's frame restricted to the subset, evaluated by the same
shapes (``deltas[:, proxy.vertex_index]``), never an approximation of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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


#: playback proxy size: about this many triangles (points for a point cloud)
PROXY_TRIANGLES = 6000


@dataclass(frozen=True)
class PlaybackProxy:
    """A light stand-in of a target for fast playback (see the module docstring).

    vertex_index : (m,) int64  the target vertices the proxy's vertices are (sorted, unique)
    triangles    : (t, 3) int64  proxy triangles over those m vertices ((0, 3) for a point cloud)
    """

    vertex_index: np.ndarray
    triangles: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertex_index))

    def restrict(self, values: np.ndarray) -> np.ndarray:
        """``values[..., vertex_index, :]``: per-target-vertex values (N, ...) or (k, N, ...) on the proxy."""
        values = np.asarray(values)
        return values[self.vertex_index] if values.ndim < 3 else values[:, self.vertex_index]


def playback_proxy(vertices, triangles=None, max_triangles: int = PROXY_TRIANGLES) -> PlaybackProxy | None:
    """A :class:`PlaybackProxy` of about ``max_triangles`` triangles, or None when the target is that small.

    vertices  : (N, 3) float  the target neutral
    triangles : (f, 3) int    its triangles (None or empty: a point cloud, proxied by an even
                subset of about ``max_triangles`` points)

    The surface is decimated by quadric edge collapses (fast-simplification), then every
    decimated vertex is snapped to its nearest target vertex; triangles that collapse onto a
    repeated vertex are dropped. The decimation runs in units of the surface's size, so the
    proxy does not depend on the units (nor, up to floating-point ties, on the orientation).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {vertices.shape}")
    if max_triangles < 4:
        raise ValueError(f"max_triangles must be at least 4, got {max_triangles}")
    n = len(vertices)
    if triangles is None or len(triangles) == 0:
        if n <= max_triangles:
            return None
        index = np.unique(np.linspace(0, n - 1, max_triangles).round().astype(np.int64))
        return PlaybackProxy(index, np.zeros((0, 3), np.int64))
    triangles = np.asarray(triangles, dtype=np.int64)
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must be (f, 3), got {triangles.shape}")
    if len(triangles) <= 1.5 * max_triangles:
        return None
    import fast_simplification
    from scipy.spatial import cKDTree

    used = np.unique(triangles)  # decimate only the referenced vertices (loose points stay out)
    local = np.full(n, -1, np.int64)
    local[used] = np.arange(len(used))
    surface = vertices[used]
    low, high = surface.min(axis=0), surface.max(axis=0)
    size = max(float(np.linalg.norm(high - low)), np.finfo(float).tiny)
    # in units of the surface's size: the decimation's error thresholds are absolute
    points, faces = fast_simplification.simplify((surface - 0.5 * (low + high)) / size,
                                                 local[triangles].astype(np.int32), target_count=int(max_triangles))
    points = points * size + 0.5 * (low + high)
    _, nearest = cKDTree(surface).query(points)
    snapped = used[np.asarray(nearest, dtype=np.int64)][np.asarray(faces, dtype=np.int64)]  # (t, 3) target ids
    keep = (snapped[:, 0] != snapped[:, 1]) & (snapped[:, 1] != snapped[:, 2]) & (snapped[:, 0] != snapped[:, 2])
    index, inverse = np.unique(snapped[keep], return_inverse=True)
    return PlaybackProxy(index, inverse.reshape(-1, 3).astype(np.int64))
