"""gPC basis: orthonormality, term counts, collocation conditioning, moments."""
from math import comb

import numpy as np
import pytest
from scipy import special

from rt.estimation.gpc import (
    Family, GpcBasis, hammersley, mean_cov_from_coefficients, num_terms, orthonormal_1d,
    total_degree_indices,
)


@pytest.mark.parametrize("family", [Family(), Family(2.0, 5.0), Family(1.0, 5.0), Family(0.5, 0.5)])
def test_one_dimensional_families_are_orthonormal_by_quadrature(family):
    # Gauss-Jacobi quadrature for the family's own weight, exact to degree 2*40-1
    a, b = family.beta - 1.0, family.alpha - 1.0
    x, w = special.roots_jacobi(40, a, b)
    w = w / w.sum()
    psi = orthonormal_1d(x, 6, family)
    gram = psi.T @ (psi * w[:, None])
    np.testing.assert_allclose(gram, np.eye(7), atol=1e-10)


def test_beta_1_1_is_legendre():
    x = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(orthonormal_1d(x, 5, Family(1.0, 1.0)),
                               np.column_stack([np.sqrt(2 * k + 1) * special.eval_legendre(k, x) for k in range(6)]))


@pytest.mark.parametrize("n,po", [(1, 3), (3, 2), (9, 1), (4, 4), (2, 0)])
def test_number_of_terms(n, po):
    idx = total_degree_indices(n, po)
    assert idx.shape == (comb(n + po, po), n) == (num_terms(n, po), n)
    assert not idx[0].any()                      # Psi_1 = 1
    assert idx.sum(axis=1).max() == po
    assert len({tuple(r) for r in idx}) == idx.shape[0]


def test_hammersley_conditioning_matches_the_design_note():
    # docs/METHOD.md: n = 9, PO = 1: Q = 1 singular (~1e18), Q = 2 about 3.4, Q = 3 about 2.4
    with pytest.raises(ValueError, match="ill-conditioned"):
        GpcBasis(9, 1, q=1)
    assert 3.0 < GpcBasis(9, 1, q=2).cond < 3.9
    assert 2.1 < GpcBasis(9, 1, q=3).cond < 2.7


def test_hammersley_first_coordinate_is_stratified():
    p = hammersley(20, 3)
    np.testing.assert_allclose(np.sort(p[:, 0]), (np.arange(20) + 0.5) / 20)
    assert np.all((p >= 0) & (p < 1))


def test_pseudo_inverse_recovers_coefficients():
    basis = GpcBasis(3, 2, q=3)
    rng = np.random.default_rng(1)
    coef = rng.normal(size=(basis.n_terms, 2))
    values = basis.A @ coef
    np.testing.assert_allclose(basis.A_pinv @ values, coef, atol=1e-10)


def test_mean_and_covariance_from_coefficients_match_monte_carlo():
    basis = GpcBasis(2, 2, q=3)
    rng = np.random.default_rng(2)
    coef = rng.normal(size=(2, basis.n_terms))           # two quantities
    xi = rng.uniform(-1, 1, (400_000, 2))
    samples = basis.evaluate(xi) @ coef.T
    mean, cov = mean_cov_from_coefficients(coef)
    np.testing.assert_allclose(samples.mean(axis=0), mean, atol=0.01)
    np.testing.assert_allclose(np.cov(samples.T), cov, rtol=0.02, atol=0.01)


def test_random_points_are_seeded():
    a = GpcBasis(9, 1, q=2, points="random", seed=5)
    b = GpcBasis(9, 1, q=2, points="random", seed=5)
    np.testing.assert_array_equal(a.points, b.points)
