"""The two sparse factorisations: many right-hand sides, and cheap refactoring."""

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from faceapp.core.sparse_factor import DiagonalShift, RefactorableFactor, SparseFactor


def _spd(n: int, seed: int, extra_pairs: int = 0) -> sp.csr_matrix:
    """A sparse symmetric positive definite matrix: a path graph's Laplacian (plus random edges)
    and a positive diagonal."""
    rng = np.random.default_rng(seed)
    pairs = [(i, i + 1) for i in range(n - 1)] + [tuple(rng.choice(n, 2, replace=False)) for _ in range(extra_pairs)]
    i, j = np.array(pairs).T
    adjacency = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adjacency = ((adjacency + adjacency.T) > 0).astype(float)
    laplacian = sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency
    return (laplacian + sp.diags(rng.uniform(0.1, 1.0, n))).tocsr()


@pytest.mark.parametrize("factor_type", [SparseFactor, RefactorableFactor])
def test_factors_solve_every_column(factor_type):
    matrix = _spd(200, 0, extra_pairs=50)
    rhs = np.random.default_rng(1).normal(size=(200, 4))
    solution = factor_type(matrix).solve(rhs)
    assert solution.shape == (200, 4)
    np.testing.assert_allclose(matrix @ solution, rhs, atol=1e-10)
    np.testing.assert_allclose(factor_type(matrix).solve(rhs[:, 0]), spsolve(matrix.tocsc(), rhs[:, 0]), atol=1e-10)
    with pytest.raises(ValueError, match="rows"):
        factor_type(matrix).solve(rhs[:10])


def test_refactor_keeps_the_ordering_for_the_same_pattern_only():
    matrix = _spd(300, 2, extra_pairs=80)
    factor = RefactorableFactor(matrix)
    rhs = np.random.default_rng(3).normal(size=(300, 3))
    # new values, same pattern (the registration's new match weights on the diagonal): updated in place
    reweighted = (matrix + sp.diags(np.linspace(0.0, 5.0, 300))).tocsr()
    same = factor.refactor(reweighted)
    assert same is factor
    np.testing.assert_allclose(reweighted @ same.solve(rhs), rhs, atol=1e-10)
    # a different pattern: a new factor, still exact
    other_matrix = (reweighted + _spd(300, 4, extra_pairs=80)).tocsr()
    other = factor.refactor(other_matrix)
    assert other is not factor
    np.testing.assert_allclose(other_matrix @ other.solve(rhs), rhs, atol=1e-10)



@pytest.mark.parametrize("diagonal_stored", [True, False])
def test_a_diagonal_shift_is_the_sum_with_the_diagonal_and_refactors_in_place(diagonal_stored):
    """DiagonalShift.upper(d) is the upper triangle of base + diag(d), value for value, also when
    base stores no entry for part of its diagonal; the factor refactors in place from it."""
    base = _spd(150, 5, extra_pairs=40)
    if not diagonal_stored:
        base = base.tolil()
        base[7, 7] = 0.0
        base = base.tocsr()
        base.eliminate_zeros()
    shift = DiagonalShift(base)
    rng = np.random.default_rng(6)
    rhs = rng.normal(size=(150, 3))
    factor = None
    for _ in range(3):
        diagonal = rng.uniform(0.5, 2.0, 150)
        upper = shift.upper(diagonal)
        expected = RefactorableFactor._upper(base + sp.diags(diagonal))
        assert np.array_equal(upper.indptr, expected.indptr) and np.array_equal(upper.indices, expected.indices)
        assert np.array_equal(upper.data, expected.data)
        again = RefactorableFactor(upper, upper=True) if factor is None else factor.refactor(upper, upper=True)
        assert factor is None or again is factor
        factor = again
        np.testing.assert_allclose((base + sp.diags(diagonal)) @ factor.solve(rhs), rhs, atol=1e-10)
