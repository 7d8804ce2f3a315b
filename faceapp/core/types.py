"""Shared type aliases and boundary checks for the numerical core.

Shapes are written in docstrings as ``(n, 3) float``; these aliases only name the dtype.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def as_points(points, name: str = "points", dim: int = 3) -> FloatArray:
    """Return ``points`` as a C-contiguous (m, dim) float64 array or raise ValueError.

    points : (m, dim) array-like
    """
    array = np.ascontiguousarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != dim:
        raise ValueError(f"{name} must have shape (m, {dim}), got {array.shape}")
    return array


def as_finite_points(points, name: str = "points", dim: int = 3) -> FloatArray:
    """Like :func:`as_points` but also refuse NaN or infinite coordinates."""
    array = as_points(points, name, dim)
    if not np.isfinite(array).all():
        bad = int((~np.isfinite(array)).any(axis=1).sum())
        raise ValueError(f"{name} has {bad} rows with NaN or infinite coordinates")
    return array


def as_triangles(faces, n_vertices: int | None = None, name: str = "faces") -> IntArray:
    """Return ``faces`` as a (f, 3) int64 array, checking indices against ``n_vertices``.

    faces : (f, 3) array-like of int
    """
    array = np.ascontiguousarray(faces, dtype=np.int64)
    if array.size == 0:
        return array.reshape(0, 3)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (f, 3), got {array.shape}")
    if n_vertices is not None and (array.min() < 0 or array.max() >= n_vertices):
        raise ValueError(f"{name} index out of range [0, {n_vertices})")
    return array
