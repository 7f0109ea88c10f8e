"""The fixed-order linear algebra the generator uses instead of OpenBLAS and LAPACK: the same
answers as numpy's to rounding, on the shapes the loops give (tall, wide, rank-deficient)."""

import numpy as np
import pytest

from hybridmech.sim import linalg


@pytest.mark.parametrize("shape", [(3, 2), (6, 3), (3, 3), (6, 8), (12, 10), (1, 4)])
def test_least_squares_and_products_agree_with_numpy(shape):
    rng = np.random.default_rng(sum(shape))
    a, b, many = rng.normal(size=shape), rng.normal(size=shape[0]), rng.normal(size=(shape[0], 3))
    np.testing.assert_allclose(linalg.lstsq(a, b), np.linalg.lstsq(a, b, rcond=None)[0], atol=1e-12)
    np.testing.assert_allclose(linalg.lstsq(a, many), np.linalg.lstsq(a, many, rcond=None)[0], atol=1e-12)
    np.testing.assert_allclose(np.sort(linalg.singular_values(a)), np.sort(np.linalg.svd(a, compute_uv=False)), atol=1e-12)
    np.testing.assert_allclose(linalg.matmul(a.T, many), a.T @ many, atol=1e-13)
    np.testing.assert_allclose(linalg.matmul(b, a), b @ a, atol=1e-13)
    assert linalg.norm(b) == pytest.approx(np.linalg.norm(b), rel=1e-15)


def test_a_rank_deficient_system_gets_the_minimum_norm_solution_and_its_rank():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 2)) @ rng.normal(size=(2, 5))  # rank 2, as redundant loop rows give
    b = rng.normal(size=6)
    np.testing.assert_allclose(linalg.lstsq(a, b), np.linalg.lstsq(a, b, rcond=None)[0], atol=1e-12)
    assert linalg.rank(a, tol=1e-8) == np.linalg.matrix_rank(a, tol=1e-8) == 2
    assert linalg.rank(np.zeros((3, 4)), tol=1e-8) == 0 and not linalg.lstsq(np.zeros((3, 4)), np.ones(3)).any()


def test_sums_run_in_index_order():
    # 1 + 1e-16 + 1e-16 … rounds back to 1 at each step in index order; a pairwise or fused sum would not
    row = np.array([1.0, *([1e-16] * 15)])
    assert linalg.dot(row, np.ones(16)) == 1.0 == linalg.matmul(row, np.ones(16))
