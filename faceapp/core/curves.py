"""AU temporal curves: how strongly each Action Unit is activated over a clip.

The paper (after Yu, Garrod & Schyns 2012, whose psychophysics produced its curves) describes
the activation of one AU over time with six parameters: onset latency, peak latency, offset
latency, peak amplitude, acceleration and deceleration. Neither paper gives the formula; this
module fixes one, a piecewise cubic Hermite curve:

* ``onset``, ``peak``, ``offset`` (seconds from the clip's start, ``0 <= onset < peak < offset``):
  the curve is exactly 0 up to ``onset`` and from ``offset`` on, rises monotonically on
  ``[onset, peak]``, reaches exactly ``amplitude`` at ``peak`` and falls monotonically on
  ``[peak, offset]``. The slope is zero at the peak on both sides (a smooth maximum).
* ``amplitude`` in ``[0, 1]``: the peak weight of the AU's shape (1 = the recorded full AU).
* ``acceleration`` in ``[0, 1]``: how abruptly the AU sets off at its onset. The rise leaves 0
  with a slope of ``3 * acceleration`` times its mean slope ``amplitude / (peak - onset)``.
  0: it starts from rest and speeds up gradually (an S-shaped rise, fastest half-way, smooth
  at the onset); 1: it starts at full speed (three times the mean slope: an instantaneous,
  i.e. maximal, acceleration at the onset) and slows into the peak; in between, the moment of
  fastest rise moves from mid-rise towards the onset.
* ``deceleration`` in ``[0, 1]``: how abruptly the AU stops at its offset, the mirror image of
  acceleration. The fall reaches 0 with a slope of ``-3 * deceleration`` times its mean slope.
  0: it comes to rest gradually (an S-shaped fall, smooth at the offset); 1: it is still
  moving at three times the mean speed when it hits neutral (a maximal deceleration).

On the rise, with ``u = (t - onset) / (peak - onset)`` and ``a = acceleration``,

    w(t) = amplitude * (3u^2 - 2u^3 + 3a (u^3 - 2u^2 + u))

(the cubic Hermite segment from (0, 0) with slope ``3a`` to (1, 1) with slope 0); the fall is
the same formula mirrored in time with ``d = deceleration``. For ``a, d`` in ``[0, 1]`` both
segments are monotone (the derivative ``(1 - u)(3a + (6 - 9a)u)`` is non-negative on [0, 1]),
which is why the range stops at 1: a start slope above 3 times the mean would overshoot.

A :class:`MultiCurve` is a sum of such bumps (a multimodal activation, which the paper names
as future work). Its sum must stay within ``[0, 1]``; the maximum is computed exactly (the sum
is a piecewise cubic) and a set of bumps that overlaps above 1 is refused rather than clipped.

A :class:`Clip` is a named set of curves keyed by AU (``"AU12"``, ``"AU12L"`` ...) with a frame
rate and a frame count; frame ``i`` (0-based) is at ``t = i / fps``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Union

import numpy as np

from faceapp.core.types import FloatArray
from faceapp.errors import CurveError

AMPLITUDE_RANGE = (0.0, 1.0)
SHAPE_RANGE = (0.0, 1.0)  # acceleration and deceleration
DEFAULT_FPS = 24.0
DEFAULT_FRAMES = 30
CURVE_PARAMETERS = ("onset", "peak", "offset", "amplitude", "acceleration", "deceleration")
_SUM_TOLERANCE = 1e-9


def _rise(u: np.ndarray, a) -> np.ndarray:
    """Unit rise on u in [0, 1]: Hermite from (0, 0), slope 3a, to (1, 1), slope 0."""
    u2 = u * u
    u3 = u2 * u
    return 3.0 * u2 - 2.0 * u3 + 3.0 * a * (u3 - 2.0 * u2 + u)


def _rise_slope(u: np.ndarray, a) -> np.ndarray:
    """d/du of :func:`_rise`."""
    return (1.0 - u) * (3.0 * a + (6.0 - 9.0 * a) * u)


def _check_finite_number(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CurveError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise CurveError(f"{name} must be finite, got {number}")
    return number


@dataclass(frozen=True)
class AUCurve:
    """One unimodal activation bump (see the module docstring for the exact formula).

    onset, peak, offset : float  seconds from the clip start, ``0 <= onset < peak < offset``
    amplitude           : float  peak weight in ``[0, 1]``
    acceleration        : float  in ``[0, 1]``, abruptness of the start (0 smooth, 1 abrupt)
    deceleration        : float  in ``[0, 1]``, abruptness of the stop (0 smooth, 1 abrupt)

    Invalid parameters raise :class:`faceapp.errors.CurveError` on construction.
    """

    onset: float
    peak: float
    offset: float
    amplitude: float = 1.0
    acceleration: float = 0.5
    deceleration: float = 0.5

    def __post_init__(self):
        for name in CURVE_PARAMETERS:
            object.__setattr__(self, name, _check_finite_number(getattr(self, name), name))
        validate_curve(self)

    @property
    def rise_duration(self) -> float:
        return self.peak - self.onset

    @property
    def fall_duration(self) -> float:
        return self.offset - self.peak

    @property
    def bumps(self) -> tuple["AUCurve", ...]:
        return (self,)

    @property
    def maximum(self) -> float:
        return self.amplitude

    def sample(self, times) -> FloatArray:
        """Weights at ``times``.

        times   : (m,) float  seconds (any order, any values)
        returns : (m,) float  0 outside ``[onset, offset]``
        """
        t = np.asarray(times, dtype=np.float64)
        return _sample_bumps(t.ravel(), _bump_table((self,))).reshape(t.shape)

    def to_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in CURVE_PARAMETERS}


def validate_curve(curve: AUCurve) -> None:
    """Raise :class:`CurveError` naming the first broken rule of an :class:`AUCurve`'s parameters."""
    if curve.onset < 0:
        raise CurveError(f"onset latency {curve.onset:g} s is negative (times count from the clip start)")
    if curve.peak < curve.onset:
        raise CurveError(f"onset latency {curve.onset:g} s is after the peak latency {curve.peak:g} s")
    if curve.peak == curve.onset:
        raise CurveError(f"rise duration is zero (onset = peak = {curve.peak:g} s); the curve must rise continuously")
    if curve.offset < curve.peak:
        raise CurveError(f"peak latency {curve.peak:g} s is after the offset latency {curve.offset:g} s")
    if curve.offset == curve.peak:
        raise CurveError(f"fall duration is zero (peak = offset = {curve.peak:g} s); the curve must fall continuously")
    low, high = AMPLITUDE_RANGE
    if not low <= curve.amplitude <= high:
        raise CurveError(f"peak amplitude {curve.amplitude:g} is outside [{low:g}, {high:g}]")
    low, high = SHAPE_RANGE
    for name in ("acceleration", "deceleration"):
        value = getattr(curve, name)
        if not low <= value <= high:
            raise CurveError(f"{name} {value:g} is outside [{low:g}, {high:g}] (above 1 the curve would overshoot)")


def _bump_table(bumps) -> FloatArray:
    """(b, 6) float: the parameters of every bump, in :data:`CURVE_PARAMETERS` order."""
    return np.array([[getattr(b, name) for name in CURVE_PARAMETERS] for b in bumps], dtype=np.float64).reshape(-1, 6)


def _sample_bumps(t: FloatArray, table: FloatArray) -> FloatArray:
    """(m,) float: the sum of the bumps in ``table`` (b, 6) at times ``t`` (m,)."""
    out = np.zeros(t.shape, dtype=np.float64)
    for onset, peak, offset, amplitude, acceleration, deceleration in table:
        rising = (t > onset) & (t <= peak)
        falling = (t > peak) & (t < offset)
        out[rising] += amplitude * _rise((t[rising] - onset) / (peak - onset), acceleration)
        out[falling] += amplitude * _rise((offset - t[falling]) / (offset - peak), deceleration)
    return out


def _sum_maximum(table: FloatArray) -> tuple[float, float]:
    """Exact maximum of a sum of bumps: (value, time).

    Between consecutive breakpoints (every onset, peak and offset) each bump is one cubic, so
    the sum is one cubic whose derivative is a quadratic: fit it from three interior slopes
    and test its roots and the interval ends.
    """
    knots = np.unique(table[:, :3].ravel())
    left, right = knots[:-1], knots[1:]
    width = right - left
    samples = left[:, None] + width[:, None] * np.array([0.25, 0.5, 0.75])  # (i, 3), strictly inside
    slopes = np.zeros_like(samples)
    for onset, peak, offset, amplitude, acceleration, deceleration in table:
        rising = (samples > onset) & (samples < peak)
        falling = (samples > peak) & (samples < offset)
        rise_u = (samples - onset) / (peak - onset)
        fall_u = (offset - samples) / (offset - peak)
        slopes += np.where(rising, amplitude / (peak - onset) * _rise_slope(np.clip(rise_u, 0, 1), acceleration), 0.0)
        slopes -= np.where(falling, amplitude / (offset - peak) * _rise_slope(np.clip(fall_u, 0, 1), deceleration), 0.0)
    # quadratic through the slopes at s = 0.25, 0.5, 0.75 (s the position within the interval)
    s = np.array([0.25, 0.5, 0.75])
    coefficients = np.linalg.solve(np.vander(s, 3), slopes.T).T  # (i, 3): c2 s^2 + c1 s + c0
    candidates = [knots]
    for (c2, c1, c0), lo, w in zip(coefficients, left, width):
        roots = np.roots([c2, c1, c0])  # strips leading zeros; empty when all are zero
        roots = roots[np.isreal(roots)].real
        roots = roots[(roots > 0) & (roots < 1)]
        candidates.append(lo + w * roots)
    times = np.concatenate(candidates)
    values = _sample_bumps(times, table)
    best = int(np.argmax(values))
    return float(values[best]), float(times[best])


@dataclass(frozen=True)
class MultiCurve:
    """A multimodal activation: the sum of several :class:`AUCurve` bumps.

    bumps : tuple of AUCurve (at least one); their sum must stay within ``[0, 1]`` everywhere
    (checked exactly; :class:`CurveError` otherwise: the sum is never silently clipped).
    """

    bumps: tuple[AUCurve, ...]
    _peak: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        bumps = tuple(self.bumps)
        if not bumps:
            raise CurveError("a multi-bump curve needs at least one bump")
        for b in bumps:
            if not isinstance(b, AUCurve):
                raise CurveError(f"a multi-bump curve is made of AU curves, got {type(b).__name__}")
        object.__setattr__(self, "bumps", bumps)
        value, time = _sum_maximum(_bump_table(bumps))
        high = AMPLITUDE_RANGE[1]
        if value > high + _SUM_TOLERANCE:
            raise CurveError(f"the bumps add up to {value:.3g} at {time:.3g} s, above the maximum amplitude {high:g}")
        object.__setattr__(self, "_peak", (value, time))

    @property
    def onset(self) -> float:
        return min(b.onset for b in self.bumps)

    @property
    def offset(self) -> float:
        return max(b.offset for b in self.bumps)

    @property
    def maximum(self) -> float:
        """The largest weight the sum reaches."""
        return self._peak[0]

    @property
    def peak(self) -> float:
        """The time at which the sum is largest."""
        return self._peak[1]

    def sample(self, times) -> FloatArray:
        """Weights at ``times``: (m,) float in, (m,) float out (the sum of the bumps)."""
        t = np.asarray(times, dtype=np.float64)
        return _sample_bumps(t.ravel(), _bump_table(self.bumps)).reshape(t.shape)


Curve = Union[AUCurve, MultiCurve]


def curve_from_bumps(bumps) -> Curve:
    """An :class:`AUCurve` for one bump, a :class:`MultiCurve` for several."""
    bumps = tuple(bumps)
    return bumps[0] if len(bumps) == 1 else MultiCurve(bumps)


def frame_times(fps: float, frames: int) -> FloatArray:
    """(f,) float: the time of every frame, ``i / fps`` for ``i = 0 .. frames - 1``."""
    fps = _check_finite_number(fps, "fps")
    if fps <= 0:
        raise CurveError(f"fps must be positive, got {fps:g}")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise CurveError(f"the frame count must be a positive integer, got {frames!r}")
    return np.arange(int(frames), dtype=np.float64) / fps


def sample_clip(curves: Mapping[str, Curve], fps: float = DEFAULT_FPS,
                frames: int = DEFAULT_FRAMES) -> tuple[FloatArray, FloatArray]:
    """Sample every curve at every frame.

    curves  : {key: AUCurve | MultiCurve}, k of them (the column order is the mapping's order)
    returns : (times (f,) float, weights (f, k) float)
    """
    times = frame_times(fps, frames)
    weights = np.zeros((len(times), len(curves)), dtype=np.float64)
    for column, curve in enumerate(curves.values()):
        weights[:, column] = curve.sample(times)
    return times, weights


@dataclass(frozen=True, eq=False)
class Clip:
    """A named animation clip: one curve per AU key, sampled at ``fps`` for ``frames`` frames.

    name        : str   e.g. ``"happiness"``
    curves      : {AU key: AUCurve | MultiCurve}
    fps         : float frames per second (default 24, the paper's)
    frames      : int   frame count (default 30, the paper's)
    description : str   free text (what the clip shows)
    source      : str   where the AU choice and timing come from
    """

    name: str
    curves: Mapping[str, Curve]
    fps: float = DEFAULT_FPS
    frames: int = DEFAULT_FRAMES
    description: str = ""
    source: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise CurveError("a clip needs a non-empty name")
        curves = dict(self.curves)
        for key, curve in curves.items():
            if not isinstance(key, str) or not key:
                raise CurveError(f"clip {self.name!r}: AU keys must be non-empty strings, got {key!r}")
            if not isinstance(curve, (AUCurve, MultiCurve)):
                raise CurveError(f"clip {self.name!r}: {key} is not a curve ({type(curve).__name__})")
        object.__setattr__(self, "curves", curves)
        frame_times(self.fps, self.frames)  # validates fps and frames
        object.__setattr__(self, "fps", float(self.fps))
        object.__setattr__(self, "frames", int(self.frames))

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.curves)

    @property
    def duration(self) -> float:
        """Seconds covered by the frames (``frames / fps``)."""
        return self.frames / self.fps

    @property
    def times(self) -> FloatArray:
        """(f,) float: the frame times."""
        return frame_times(self.fps, self.frames)

    def sample(self) -> tuple[FloatArray, FloatArray]:
        """(times (f,) float, weights (f, k) float), columns in :attr:`keys` order."""
        return sample_clip(self.curves, self.fps, self.frames)

    def unfinished_keys(self) -> tuple[str, ...]:
        """AU keys whose curve is still above 0 at the last frame (their offset is after it)."""
        last = (self.frames - 1) / self.fps
        return tuple(key for key, curve in self.curves.items() if curve.offset > last)

    def with_timing(self, fps: float | None = None, frames: int | None = None) -> "Clip":
        """The same curves sampled at another frame rate or frame count."""
        return Clip(self.name, self.curves, self.fps if fps is None else fps,
                    self.frames if frames is None else frames, self.description, self.source)
