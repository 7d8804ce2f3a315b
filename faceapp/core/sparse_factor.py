"""Sparse factorisations of symmetric positive definite matrices, the two ways faceapp uses them.

- :class:`SparseFactor`: factor once, solve many right-hand sides (the transfer: every shape's
  x, y and z at once). cholespy's supernodal Cholesky, whose blocked solve is about 3x faster
  than column-by-column solves.
- :class:`RefactorableFactor`: factor often, solve a few right-hand sides (the registration: a
  new factor whenever the match set changes). qdldl's LDL^T keeps its fill-reducing ordering
  and symbolic analysis, so a matrix of the same sparsity pattern is refactored numerically
  only: measured 2.5 ms against cholespy's 15-20 ms for the head level (1,527 unknowns) and
  18 ms against 56-73 ms for the dense level (4,624).

Both fall back to SciPy's SuperLU when their library is missing.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from faceapp.core.types import FloatArray


def _square(matrix) -> int:
    if matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"matrix must be square, got {matrix.shape}")
    return int(matrix.shape[0])


def _checked_rhs(rhs, n: int) -> FloatArray:
    b = np.ascontiguousarray(rhs, dtype=np.float64)
    if b.shape[0] != n:
        raise ValueError(f"rhs must have {n} rows, got {b.shape}")
    return b


class SparseFactor:
    """A Cholesky factor of a sparse symmetric positive definite matrix, for many solves.

    matrix : (n, n) sparse, symmetric positive definite
    """

    def __init__(self, matrix):
        matrix = sp.coo_matrix(matrix)
        self.n = _square(matrix)
        try:
            import cholespy
        except ImportError:  # pragma: no cover - cholespy is a dependency
            from scipy.sparse.linalg import splu

            self._lu = splu(matrix.tocsc())
            self._chol = None
        else:
            lower = sp.tril(matrix).tocoo()
            self._chol = cholespy.CholeskySolverD(
                self.n, lower.row.astype(np.int32), lower.col.astype(np.int32),
                np.ascontiguousarray(lower.data, dtype=np.float64), cholespy.MatrixType.COO)

    def solve(self, rhs) -> FloatArray:
        """(n, k) float: the solution for every column of ``rhs`` (n, k) (or (n,))."""
        b = _checked_rhs(rhs, self.n)
        if self._chol is None:  # pragma: no cover
            return self._lu.solve(b)
        x = np.zeros_like(b)
        if b.size:
            self._chol.solve(b, x)
        return x


class RefactorableFactor:
    """An LDL^T factor of a sparse symmetric positive definite matrix that refactors cheaply.

    matrix : (n, n) sparse, symmetric positive definite (only its upper triangle is read)
    upper  : ``matrix`` is already its upper triangle as sorted CSC (:meth:`DiagonalShift.upper`)
    """

    def __init__(self, matrix, *, upper: bool = False):
        upper = matrix if upper else self._upper(matrix)
        self.n = _square(upper)
        self._pattern = (upper.indptr, upper.indices)
        try:
            import qdldl
        except ImportError:  # pragma: no cover - qdldl is a dependency
            from scipy.sparse.linalg import splu

            self._solver = None
            self._lu = splu(sp.csc_matrix(matrix))
        else:
            self._solver = qdldl.Solver(upper, upper=True)

    @staticmethod
    def _upper(matrix) -> sp.csc_matrix:
        upper = sp.triu(matrix, format="csc")
        upper.sort_indices()
        return upper

    def refactor(self, matrix, *, upper: bool = False) -> "RefactorableFactor":
        """The factor of ``matrix``: this one, updated in place when ``matrix`` has the sparsity
        pattern it was built with (numeric factorisation only), else a new one (``upper`` as in
        the constructor)."""
        upper = matrix if upper else self._upper(matrix)
        same = (self._solver is not None and upper.shape == (self.n, self.n)
                and np.array_equal(upper.indptr, self._pattern[0])
                and np.array_equal(upper.indices, self._pattern[1]))
        if not same:
            return RefactorableFactor(upper, upper=True)
        self._solver.update(upper, upper=True)
        return self

    def solve(self, rhs) -> FloatArray:
        """(n, k) float: the solution for every column of ``rhs`` (n, k) (or (n,))."""
        b = _checked_rhs(rhs, self.n)
        if self._solver is None:  # pragma: no cover
            return self._lu.solve(b)
        if b.ndim == 1:
            return self._solver.solve(b)
        return np.stack([self._solver.solve(b[:, j]) for j in range(b.shape[1])], axis=1) if b.shape[1] else b.copy()


class DiagonalShift:
    """``base + diag(d)`` for one sparse symmetric ``base`` and many diagonals ``d``, as the sorted
    CSC upper triangle :class:`RefactorableFactor` reads (``upper=True``). The triangle and its
    diagonal's slots are found once; each shift then only adds ``d`` to the diagonal's values,
    the same numbers as ``base + scipy.sparse.diags(d)`` (the registration refactors a stiffness
    step's matrix with new data weights up to a few times).

    base : (n, n) sparse, symmetric
    """

    def __init__(self, base):
        self._base = sp.csr_matrix(base)
        upper = RefactorableFactor._upper(self._base)
        n = _square(upper)
        # a sorted upper-triangular column ends with its diagonal entry, when it is stored
        last = upper.indptr[1:] - 1
        stored = bool((np.diff(upper.indptr) > 0).all() and np.array_equal(upper.indices[last], np.arange(n)))
        self._upper = upper if stored else None
        self._diagonal_slots = last

    def upper(self, diagonal) -> sp.csc_matrix:
        """(n, n) sorted CSC: the upper triangle of ``base + diag(diagonal)`` ((n,) float)."""
        if self._upper is None:                          # a diagonal entry missing: the plain sum
            return RefactorableFactor._upper(self._base + sp.diags(diagonal))
        shifted = self._upper.copy()
        shifted.data[self._diagonal_slots] += diagonal
        return shifted
