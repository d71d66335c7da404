"""Confidence intervals of least-squares estimates whose residuals are correlated.

For ``θ̂ = argmin Σ rᵢ(θ)²`` the textbook covariance ``s²(JᵀJ)⁻¹`` assumes white residuals.
Simulation residuals are not white (a velocity error persists for a few lag time constants,
the camera noise is white but the model error is not), which makes that formula too
optimistic. We use the sandwich estimator with a Newey–West (Bartlett-weighted) long-run
covariance of the score ``gᵢ = Jᵢ rᵢ``::

    cov = H⁻¹ S H⁻¹,   H = JᵀJ,   S = Σ_{|k|≤K} (1 − |k|/(K+1)) Σᵢ gᵢ gᵢ₊ₖᵀ

which is consistent under serial correlation and unequal variances. Independent residual
blocks (velocity, deflection, separate recordings) contribute separate terms to ``S``.

The drive's regime (lag or acceleration-limited) is decided at every cycle's start, so the
cost has small jumps wherever a parameter moves a regime switch by a cycle; there the
Jacobian understates the estimator's spread. A delete-one-block jackknife
(:func:`jackknife_cov`) measures it directly; where it is larger, its excess is added
(:func:`add_block_uncertainty`).
"""

from __future__ import annotations

import numpy as np

#: two-sided 95 % quantile of the standard normal distribution.
Z95 = 1.959963984540054


def newey_west_lag(n: int) -> int:
    """The usual automatic bandwidth ``⌈4 (n/100)^{2/9}⌉``."""
    return int(np.ceil(4.0 * (max(n, 1) / 100.0) ** (2.0 / 9.0)))


def long_run_score_covariance(jac: np.ndarray, residual: np.ndarray, max_lag: int | None = None
                              ) -> np.ndarray:
    """``S`` of the module docstring for one block of consecutive residuals.

    :param jac: (n, p) Jacobian of the residuals.
    :param residual: (n,) residuals at the estimate.
    :param max_lag: Bartlett window ``K`` (default: :func:`newey_west_lag`).
    """
    g = jac * residual[:, None]
    n = len(residual)
    lag = newey_west_lag(n) if max_lag is None else max_lag
    s = g.T @ g
    for k in range(1, min(lag, n - 1) + 1):
        gamma = g[k:].T @ g[:-k]
        s += (1.0 - k / (lag + 1.0)) * (gamma + gamma.T)
    return s


def sandwich_covariance(blocks: list[tuple[np.ndarray, np.ndarray, int | None]]) -> np.ndarray:
    """Covariance of the estimate from independent residual blocks ``(jac, residual, lag)``.

    Directions the data do not determine (zero singular values of ``H``) get infinite
    variance instead of a meaningless finite one.
    """
    p = blocks[0][0].shape[1]
    # Work with unit-norm Jacobian columns so that the rank test does not depend on the
    # parameters' units (a latency in s next to a log-frequency).
    norm = np.sqrt(sum((jac**2).sum(axis=0) for jac, _, _ in blocks))
    scale = np.where(norm > 0, 1.0 / np.where(norm > 0, norm, 1.0), 0.0)
    h = np.zeros((p, p))
    s = np.zeros((p, p))
    for jac, residual, lag in blocks:
        jac = jac * scale
        h += jac.T @ jac
        s += long_run_score_covariance(jac, residual, lag)
    u, sv, vt = np.linalg.svd(h)
    tol = sv.max() * 1e-10 if sv.size and sv.max() > 0 else 1.0
    inv_sv = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0), 0.0)
    h_inv = (vt.T * inv_sv) @ u.T
    cov = h_inv @ s @ h_inv
    # A parameter that loads on a null direction of H is unidentified.
    null = vt[sv <= tol]
    cov = cov * np.outer(scale, scale)
    unidentified = norm == 0
    if len(null):
        unidentified |= (np.abs(null) > 1e-6).any(axis=0)
    cov[unidentified, :] = np.inf
    cov[:, unidentified] = np.inf
    return cov


def standard_errors(cov: np.ndarray, estimate: np.ndarray, rel_floor: float = 1e-6
                    ) -> np.ndarray:
    """Square roots of the diagonal, floored at the solver's relative tolerance.

    With noise-free data the covariance collapses to zero; the estimate is then only as exact
    as the optimiser's stopping tolerance, which the floor states.
    """
    var = np.diag(cov).copy()
    var[~np.isfinite(var)] = np.inf
    return np.maximum(np.sqrt(np.maximum(var, 0.0)), rel_floor * np.maximum(np.abs(estimate),
                                                                            1e-3))


def interval(estimate: float, std: float, log_scale: bool = False
             ) -> tuple[float, tuple[float, float], float]:
    """Point value, 95 % interval and standard error in natural units.

    :param estimate: the estimate in the fit's coordinates (``log`` of the value if
        ``log_scale``).
    :param std: its standard error in the same coordinates.
    :param log_scale: map back through ``exp`` (an asymmetric, positive interval; the
        standard error by the delta method).
    """
    lo, hi = estimate - Z95 * std, estimate + Z95 * std
    if not log_scale:
        return float(estimate), (float(lo), float(hi)), float(std)
    value = float(np.exp(estimate))
    with np.errstate(over="ignore"):
        return value, (float(np.exp(lo)), float(np.exp(hi))), float(value * std)


def jackknife_cov(estimates: np.ndarray) -> np.ndarray:
    """Delete-one-block jackknife covariance from (K, q) leave-one-block-out estimates.

    Used where the least-squares cost is not smooth (the drive's regime switches): its
    spread measures the estimator's real variability, which the Jacobian cannot see.
    """
    k = len(estimates)
    dev = estimates - estimates.mean(axis=0)
    return (k - 1) / k * dev.T @ dev


def add_block_uncertainty(cov: np.ndarray, jac: np.ndarray, block: np.ndarray,
                          extra: np.ndarray) -> np.ndarray:
    """Covariance with a larger covariance ``extra`` for the coordinates ``block``.

    Where ``extra`` exceeds the block's own covariance, the excess (its positive part) is
    added and carried into the other coordinates through the fit's conditional response
    ``δθ_o = −H_oo⁻¹ H_ob δθ_b`` (``H = JᵀJ``), to first order.
    """
    p = cov.shape[0]
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(extra))):
        return cov  # an unidentified parameter already has an infinite interval
    other = np.setdiff1d(np.arange(p), block)
    excess = extra - cov[np.ix_(block, block)]
    w, v = np.linalg.eigh((excess + excess.T) / 2.0)
    excess = (v * np.clip(w, 0.0, None)) @ v.T
    h = jac.T @ jac
    transfer = np.zeros((p, len(block)))
    transfer[block, np.arange(len(block))] = 1.0
    if len(other):
        transfer[other] = -np.linalg.lstsq(h[np.ix_(other, other)], h[np.ix_(other, block)],
                                           rcond=None)[0]
    return cov + transfer @ excess @ transfer.T
