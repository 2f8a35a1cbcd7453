"""Generalized polynomial chaos (gPC): orthonormal bases, collocation and moments.

Reference: Kolansky 2014, section 3.1, equations [2]-[6], [10]-[16], [20].

Each uncertain quantity is a series ``p = sum_j p^j Psi_j(xi)`` in orthonormal
polynomials of the germ ``xi in [-1, 1]^n``.  ``Psi_j`` are products of
one-dimensional families:

* Legendre, orthonormal under the uniform density 1/2 on [-1, 1]:
  ``psi_k(x) = sqrt(2k + 1) P_k(x)``;
* Jacobi, orthonormal under Beta(alpha, beta) mapped to [-1, 1]
  (weight ``(1 - x)^(beta - 1) (1 + x)^(alpha - 1)``, i.e. Jacobi
  ``P_k^(a=beta-1, b=alpha-1)``).  Beta(1, 1) gives Legendre exactly.

Because the basis is orthonormal and ``Psi_1 = 1``, the mean of a series is its
first coefficient and ``cov(x_d, x_j) = sum_{i>=2} x_d^i x_j^i`` [20]: the higher
coefficients are a square-root factor of the covariance.

Collocation [15]-[16]: ``Q`` points ``mu^k`` give ``A[k, j] = Psi_j(mu^k)``;
coefficients of sampled values ``X`` are ``A# X`` with the Moore-Penrose
pseudo-inverse ``A#``.  The dissertation's tables give "Q" as 6 for S = 4 and
as 1 for S = 10, so we read Q as a multiple of S: ``n_points = Q * S``.

Conditioning: with n = 9, PO = 1, Q = 1 the Hammersley design is singular
(cond about 1e18: van der Corput coordinates in prime bases larger than the
number of points are all linear in the index, hence collinear); Q = 2 gives
about 3.4, Q = 3 about 2.4.  :class:`GpcBasis` refuses a design whose
condition number exceeds ``cond_max`` rather than run on it.

Units: none; the basis is dimensionless.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement
from math import comb, sqrt

import numpy as np
from scipy import special

__all__ = [
    "Family",
    "LEGENDRE",
    "GpcBasis",
    "num_terms",
    "total_degree_indices",
    "orthonormal_1d",
    "hammersley",
    "random_points",
    "mean_cov_from_coefficients",
]

_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71)


@dataclass(frozen=True)
class Family:
    """A one-dimensional orthonormal family; ``alpha = beta = 1`` is Legendre."""

    alpha: float = 1.0
    beta: float = 1.0

    def __post_init__(self) -> None:
        if not (self.alpha > 0 and self.beta > 0):
            raise ValueError(f"Beta(alpha, beta) needs alpha, beta > 0, got ({self.alpha}, {self.beta})")

    @property
    def is_legendre(self) -> bool:
        return self.alpha == 1.0 and self.beta == 1.0

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Map uniform [0, 1] points to this family's measure on [-1, 1]."""
        if self.is_legendre:
            return 2.0 * u - 1.0
        return 2.0 * special.betaincinv(self.alpha, self.beta, u) - 1.0   # the Beta ppf, without scipy.stats (~0.5 s to import)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        if self.is_legendre:
            return rng.uniform(-1.0, 1.0, size)
        return 2.0 * rng.beta(self.alpha, self.beta, size) - 1.0


LEGENDRE = Family()


def num_terms(n: int, po: int) -> int:
    """S = (n + PO)! / (n! PO!), the number of total-degree terms."""
    return comb(n + po, po)


def total_degree_indices(n: int, po: int) -> np.ndarray:
    """Multi-indices of total degree <= PO, graded, first row all zeros (Psi_1 = 1).

    Within a degree the order is that of ``combinations_with_replacement``, so for
    PO = 1 the rows are 0, e_1, ..., e_n: coefficient ``1 + d`` belongs to germ d.
    """
    if n < 1 or po < 0:
        raise ValueError(f"need n >= 1 and PO >= 0, got n={n}, PO={po}")
    rows = []
    for deg in range(po + 1):
        for combo in combinations_with_replacement(range(n), deg):
            idx = [0] * n
            for d in combo:
                idx[d] += 1
            rows.append(idx)
    out = np.array(rows, dtype=np.int64).reshape(-1, n)
    assert out.shape[0] == num_terms(n, po)
    return out


def orthonormal_1d(x: np.ndarray, deg: int, family: Family = LEGENDRE) -> np.ndarray:
    """Values ``psi_k(x)`` for k = 0..deg, shape ``(len(x), deg + 1)``."""
    x = np.asarray(x, dtype=float)
    out = np.empty((x.size, deg + 1))
    if family.is_legendre:
        for k in range(deg + 1):
            out[:, k] = sqrt(2 * k + 1) * special.eval_legendre(k, x)
        return out
    a, b = family.beta - 1.0, family.alpha - 1.0
    # Squared norms under the probability measure, by Gauss-Jacobi quadrature
    # (exact: the integrand has degree 2*deg < 2*(deg + 1)).
    nodes, weights = special.roots_jacobi(deg + 1, a, b)
    weights = weights / weights.sum()
    for k in range(deg + 1):
        norm2 = float(np.dot(weights, special.eval_jacobi(k, a, b, nodes) ** 2))
        out[:, k] = special.eval_jacobi(k, a, b, x) / sqrt(norm2)
    return out


def _van_der_corput(k: int, base: int) -> float:
    x, denom = 0.0, 1.0
    while k:
        denom *= base
        k, digit = divmod(k, base)
        x += digit / denom
    return x


def hammersley(n_points: int, dim: int) -> np.ndarray:
    """Hammersley points in [0, 1]^dim: ``((i + 1/2)/N, phi_2(i+1), phi_3(i+1), ...)``.

    The radical inverses start at index 1 (index 0 would put a point at the
    corner of every coordinate).  This is the design whose condition numbers
    docs/METHOD.md quotes (1e18 / 3.4 / 2.4 for N = 10 / 20 / 30 at n = 9).
    """
    if dim - 1 > len(_PRIMES):
        raise ValueError(f"hammersley supports up to {len(_PRIMES) + 1} dimensions, got {dim}")
    pts = np.empty((n_points, dim))
    for i in range(n_points):
        pts[i, 0] = (i + 0.5) / n_points
        for j in range(1, dim):
            pts[i, j] = _van_der_corput(i + 1, _PRIMES[j - 1])
    return pts


def random_points(n_points: int, dim: int, seed: int) -> np.ndarray:
    """A seeded uniform random sequence in [0, 1]^dim, for many parameters [3.1.1]."""
    return np.random.default_rng(seed).random((n_points, dim))


def mean_cov_from_coefficients(coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of series with coefficients ``coef`` (n x S) [20]."""
    coef = np.asarray(coef, dtype=float)
    hi = coef[:, 1:]
    return coef[:, 0].copy(), hi @ hi.T


class GpcBasis:
    """Total-degree gPC basis with a collocation design, built once.

    Attributes (all read-only after construction):
        n, po, n_terms (S), n_points (Q*S)
        indices   (S, n)  multi-indices
        points    (N, n)  collocation points mu^k in [-1, 1]^n
        A         (N, S)  A[k, j] = Psi_j(mu^k)
        A_pinv    (S, N)  Moore-Penrose pseudo-inverse [16]
        cond      condition number of A
    """

    def __init__(
        self,
        n: int,
        po: int,
        q: int = 2,
        families: tuple[Family, ...] | None = None,
        points: str = "hammersley",
        seed: int = 0,
        cond_max: float = 1e3,
    ) -> None:
        if q < 1:
            raise ValueError(f"Q (points per term) must be >= 1, got {q}")
        self.n, self.po = int(n), int(po)
        self.families = tuple(families) if families is not None else (LEGENDRE,) * self.n
        if len(self.families) != self.n:
            raise ValueError(f"need {self.n} families, got {len(self.families)}")
        self.indices = total_degree_indices(self.n, self.po)
        self.n_terms = self.indices.shape[0]
        self.n_points = q * self.n_terms
        if points == "hammersley":
            unit = hammersley(self.n_points, self.n)
        elif points == "random":
            unit = random_points(self.n_points, self.n, seed)
        else:
            raise ValueError(f"points must be 'hammersley' or 'random', got {points!r}")
        self.points = np.column_stack([f.ppf(unit[:, d]) for d, f in enumerate(self.families)])
        self.A = self.evaluate(self.points)
        self.cond = float(np.linalg.cond(self.A))
        if not np.isfinite(self.cond) or self.cond > cond_max:
            raise ValueError(
                f"collocation matrix is ill-conditioned (cond(A) = {self.cond:.3g} > {cond_max:g}) "
                f"for n={self.n}, PO={self.po}, Q={q} ({self.n_points} {points} points): "
                f"use Q >= 2 or points='random'"
            )
        self.A_pinv = np.linalg.pinv(self.A)
        for arr in (self.indices, self.points, self.A, self.A_pinv):
            arr.setflags(write=False)

    def evaluate(self, xi: np.ndarray) -> np.ndarray:
        """Basis values ``Psi_j(xi)`` at germ points ``xi`` (M, n) -> (M, S)."""
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        tables = [orthonormal_1d(xi[:, d], self.po, f) for d, f in enumerate(self.families)]
        out = np.ones((xi.shape[0], self.n_terms))
        for d in range(self.n):
            out *= tables[d][:, self.indices[:, d]]
        return out
