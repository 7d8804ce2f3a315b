"""Frame evaluation: turning per-frame AU/shape weights into target vertex positions.

Two modes, as in the paper (SPEC section 4):

* **indirect** (the default): every shape is transferred to the target once, giving deltas
  ``D_k`` (k, N, 3); a frame is ``neutral + sum_k w_k D_k``. :class:`BlendshapeEvaluator`
  keeps the deltas as one C-contiguous (k, 3S) float32 matrix over the S vertices that move
  at all, so a frame is one BLAS matrix-vector product (``sgemv``) into a preallocated
  output, or, when only a few weights are non-zero (a clip drives 2-7 AUs of 30-55 shapes),
  a weighted sum of just those rows. Many frames at once are one ``sgemm``.
* **direct**: every frame's *source* deformation ``sum_k w_k delta_k`` (n, 3) is built on the
  source (template) and handed to a per-frame transfer callable
  ``frame_transfer(source_deltas (n, 3)) -> target_deltas (N, 3)``, the deformation
  transfer and movement mapping of SPEC sections 2-3 for one frame. It is slower but captures
  how AUs combine through the local transforms. For a linear transfer both modes agree.

Both evaluators have the same interface (:class:`FrameEvaluator`): ``frame(weights)``,
``frames(weights)``, ``n_shapes``, ``n_vertices``, ``neutral``. Positions come out float32
(about 7 significant digits, what glTF stores anyway).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np

from faceapp.core.types import FloatArray, as_finite_points
from faceapp.errors import EmotionSetError

FrameTransfer = Callable[[np.ndarray], np.ndarray]
"""``frame_transfer(source_deltas (n, 3) float) -> target_deltas (N, 3) float`` for one frame."""

MODES = ("indirect", "direct")
#: below this fraction of moving vertices, the evaluator keeps only their rows
SUPPORT_FRACTION = 0.8


class FrameEvaluator(Protocol):
    """What exporters and the timeline need from an evaluator."""

    neutral: np.ndarray  # (N, 3) float32

    @property
    def n_shapes(self) -> int: ...

    @property
    def n_vertices(self) -> int: ...

    def frame(self, weights, out=None) -> np.ndarray: ...

    def frames(self, weights) -> np.ndarray: ...


def _as_deltas(deltas, n_vertices: int | None, name: str) -> np.ndarray:
    array = np.asarray(deltas)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"{name} must have shape (k, N, 3), got {array.shape}")
    if n_vertices is not None and array.shape[1] != n_vertices:
        raise ValueError(f"{name} have {array.shape[1]} vertices, the neutral has {n_vertices}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contain NaN or infinite values")
    return array


def _as_weights(weights, n_shapes: int, ndim: int) -> np.ndarray:
    array = np.asarray(weights, dtype=np.float32)
    expected = "(k,)" if ndim == 1 else "(f, k)"
    if array.ndim != ndim or array.shape[-1] != n_shapes:
        raise ValueError(f"weights must have shape {expected} with k = {n_shapes}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("weights contain NaN or infinite values")
    return array


class BlendshapeEvaluator:
    """Indirect mode: ``neutral + sum_k w_k D_k`` on the target, one BLAS call per frame.

    neutral : (N, 3) float  target neutral positions (its own vertex order)
    deltas  : (k, N, 3) float  one target delta per shape

    The deltas are copied once into a (k, 3S) float32 matrix over the S vertices that some
    shape moves (a whole head's back, neck and eyeballs do not follow the face: on such targets
    a frame costs a fraction of the full product); the other vertices keep the neutral.
    Evaluation allocates nothing shared, so one evaluator may serve several threads.
    """

    def __init__(self, neutral, deltas):
        neutral = as_finite_points(neutral, "neutral")
        deltas = _as_deltas(deltas, len(neutral), "deltas")
        self.neutral = np.ascontiguousarray(neutral, dtype=np.float32)
        self._neutral_flat = self.neutral.reshape(-1)
        n = len(neutral)
        moved = (deltas != 0).any(axis=0) if len(deltas) else np.zeros((n, 3), bool)  # (N, 3)
        moving = np.flatnonzero(moved[:, 0] | moved[:, 1] | moved[:, 2])  # (13x faster than any over axis 2)
        if len(moving) > SUPPORT_FRACTION * n:
            self._support = slice(None)
            self._basis = np.ascontiguousarray(deltas.reshape(len(deltas), -1), dtype=np.float32)
        else:
            if len(moving) and moving[-1] - moving[0] + 1 == len(moving):  # one run: a view, no gather
                self._support = slice(3 * int(moving[0]), 3 * int(moving[-1]) + 3)
            else:
                self._support = (3 * moving[:, None] + np.arange(3)).ravel()
            self._basis = np.ascontiguousarray(deltas[:, moving].reshape(len(deltas), -1), dtype=np.float32)
        self.n_moving = int(len(moving))

    @property
    def n_shapes(self) -> int:
        return int(self._basis.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def _moving_part(self, w: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``w @ basis`` (3S,) written into ``out``: sgemv, or a weighted sum of the few active rows."""
        active = np.flatnonzero(w)
        if 3 * len(active) <= self.n_shapes:
            # few active rows: out = sum_j w_j row_j in single-threaded numpy passes (measured:
            # BLAS saxpy threads stall badly on a busy machine; sgemv would read every row)
            if len(active) == 0:
                out[:] = 0.0
                return out
            np.multiply(self._basis[active[0]], w[active[0]], out=out)
            scratch = np.empty_like(out) if len(active) > 1 else None
            for j in active[1:]:
                np.multiply(self._basis[j], w[j], out=scratch)
                out += scratch
        else:
            np.dot(w, self._basis, out=out)
        return out

    def frame(self, weights, out=None) -> np.ndarray:
        """One frame's positions.

        weights : (k,) float  one weight per shape
        out     : optional (N, 3) float32 C-contiguous array to write into (no allocation)
        returns : (N, 3) float32
        """
        w = _as_weights(weights, self.n_shapes, 1)
        if out is None:
            out = np.empty_like(self.neutral)
        elif out.shape != self.neutral.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {self.neutral.shape}")
        flat = out.reshape(-1)
        if isinstance(self._support, slice) and self._support == slice(None):
            self._moving_part(w, flat)
            flat += self._neutral_flat
            return out
        np.copyto(flat, self._neutral_flat)
        if self._basis.shape[1]:
            moving = self._moving_part(w, np.empty(self._basis.shape[1], np.float32))
            flat[self._support] += moving
        return out

    def frames(self, weights) -> np.ndarray:
        """Many frames at once (one matrix product).

        weights : (f, k) float
        returns : (f, N, 3) float32
        """
        w = _as_weights(weights, self.n_shapes, 2)
        moving = w @ self._basis
        if isinstance(self._support, slice) and self._support == slice(None):
            moving += self._neutral_flat
            return moving.reshape(len(w), self.n_vertices, 3)
        out = np.repeat(self._neutral_flat[None], len(w), axis=0)
        out[:, self._support] += moving
        return out.reshape(len(w), self.n_vertices, 3)


class DirectEvaluator:
    """Direct mode: build each frame's source deformation, transfer it, add it to the target neutral.

    target_neutral : (N, 3) float
    source_deltas  : (k, n, 3) float  source (template) deviation of every shape
    frame_transfer : ``f(source_deltas (n, 3) float) -> target_deltas (N, 3) float``
    """

    def __init__(self, target_neutral, source_deltas, frame_transfer: FrameTransfer):
        if not callable(frame_transfer):
            raise TypeError("frame_transfer must be callable: (n, 3) source deltas -> (N, 3) target deltas")
        self._source = BlendshapeEvaluator(np.zeros(np.shape(source_deltas)[1:]), source_deltas)
        self.neutral = np.ascontiguousarray(as_finite_points(target_neutral, "target_neutral"), dtype=np.float32)
        self._transfer = frame_transfer

    @property
    def n_shapes(self) -> int:
        return self._source.n_shapes

    @property
    def n_vertices(self) -> int:
        return int(self.neutral.shape[0])

    def source_frame(self, weights) -> np.ndarray:
        """(n, 3) float32: the source deformation ``sum_k w_k delta_k`` for (k,) weights."""
        return self._source.frame(weights)

    def frame(self, weights, out=None) -> np.ndarray:
        """(N, 3) float32: target neutral + the transferred source deformation of (k,) weights."""
        target = np.asarray(self._transfer(self.source_frame(weights)))
        if target.shape != self.neutral.shape:
            raise ValueError(f"frame_transfer returned shape {target.shape}, expected {self.neutral.shape}")
        if out is None:
            out = np.empty_like(self.neutral)
        np.add(self.neutral, target, out=out, casting="unsafe")
        return out

    def frames(self, weights) -> np.ndarray:
        """(f, N, 3) float32 for (f, k) weights (one transfer per frame)."""
        w = _as_weights(weights, self.n_shapes, 2)
        out = np.empty((len(w), self.n_vertices, 3), dtype=np.float32)
        for i, row in enumerate(w):
            self.frame(row, out=out[i])
        return out


def shape_weight_matrix(keys: Sequence[str], shape_names: Sequence[str],
                        combinations: Mapping[str, Mapping[str, float]] | None = None) -> FloatArray:
    """(a, k) float: how a clip's a keys drive the k shapes (``shape weights = key weights @ M``).

    A key that is itself a shape name drives that shape with weight 1; any other key must be in
    ``combinations`` ({key: {shape name: weight}}, e.g. the template's AU table: AU12 ->
    mouthSmile_L + mouthSmile_R); otherwise :class:`EmotionSetError` names the key.
    """
    column = {name: i for i, name in enumerate(shape_names)}
    matrix = np.zeros((len(keys), len(shape_names)))
    for row, key in enumerate(keys):
        if key in column:
            matrix[row, column[key]] = 1.0
            continue
        if combinations is None or key not in combinations:
            raise EmotionSetError(f"{key} is neither a shape of the target nor a known AU")
        for shape, weight in combinations[key].items():
            if shape not in column:
                raise EmotionSetError(f"{key} uses the shape {shape}, which the target has no deltas for")
            matrix[row, column[shape]] += weight
    return matrix
