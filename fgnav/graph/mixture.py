"""A one-dimensional Gaussian mixture of measurement errors, fitted by expectation-maximisation.

The self-tuning error model of the real-data graphs (the idea of libRSF's adaptive mixtures,
Pfeifer & Protzel 2019): the normalised residuals ``z_i = (measured - predicted) / sigma_i``
(``sigma_i`` the file's 1-sigma of measurement ``i``) are modelled as draws from

    p(z) = sum_j pi_j N(z; mu_j, s_j^2),

whose weights, means and spreads are learnt from the residuals themselves (Dempster, Laird &
Rubin 1977; Bishop 2006 sec. 9.2). Given the component responsibilities ``g_ij`` of a
measurement, the expected negative log-likelihood in the state is quadratic::

    sum_j g_ij (z_i - mu_j)^2 / s_j^2 = w_i (z_i - m_i)^2 + const,
    w_i = sum_j g_ij / s_j^2,   m_i = sum_j g_ij mu_j / s_j^2 / w_i,

so the M-step in the state is a weighted least-squares solve of Gaussian factors with mean
offset ``sigma_i m_i`` (the expected NLOS delay) and 1-sigma ``sigma_i / sqrt(w_i)``:
:meth:`Mixture.factor_terms`. Alternating E-step, mixture M-step and state solve is a
generalised EM that never increases the mixture's negative log-likelihood of the residuals at
fixed state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Mixture", "fit_mixture"]

_MIN_SPREAD = 0.5
"""Smallest component spread [normalised units]: keeps a component from collapsing onto a
few identical residuals (the EM likelihood is unbounded there)."""


@dataclass(frozen=True)
class Mixture:
    """Mixture parameters: ``weight`` (C, J), one row of component weights per measurement
    class (e.g. a C/N0 band; C = 1 for one class) summing to 1, ``mean`` (J,), ``spread``
    (J,) > 0, in units of the measurements' own 1-sigma. Component 0 is the line-of-sight one
    (the smallest spread at initialisation; EM keeps the order)."""

    weight: np.ndarray
    mean: np.ndarray
    spread: np.ndarray

    def _logp(self, z, cls):
        z = np.asarray(z, dtype=float)[:, None]
        w = np.atleast_2d(self.weight)
        cls = np.zeros(z.shape[0], dtype=np.int64) if cls is None else np.asarray(cls)
        return (np.log(w[cls]) - np.log(self.spread)
                - 0.5 * ((z - self.mean) / self.spread) ** 2)

    def responsibilities(self, z, cls=None) -> np.ndarray:
        """Posterior component probabilities (N, J) of normalised residuals ``z`` (N,) of
        classes ``cls`` (N,) int (default all class 0)."""
        logp = self._logp(z, cls)
        logp -= logp.max(axis=1, keepdims=True)
        p = np.exp(logp)
        return p / p.sum(axis=1, keepdims=True)

    def factor_terms(self, z, cls=None) -> tuple[np.ndarray, np.ndarray]:
        """(information weight w_i (N,), mean offset m_i (N,)) of the quadratic expected cost
        (module docstring), both in normalised units."""
        g = self.responsibilities(z, cls)
        w = (g / self.spread**2).sum(axis=1)
        m = (g * self.mean / self.spread**2).sum(axis=1) / w
        return w, m

    def neg_log_likelihood(self, z, cls=None) -> float:
        """Mean negative log-likelihood of ``z`` under the mixture (constants dropped)."""
        logp = self._logp(z, cls)
        mx = logp.max(axis=1)
        return float(-np.mean(mx + np.log(np.exp(logp - mx[:, None]).sum(axis=1))))

    def as_dict(self) -> dict:
        return {"weight": self.weight.tolist(), "mean": self.mean.tolist(),
                "spread": self.spread.tolist()}


def fit_mixture(z, start: Mixture, cls=None, *, iterations: int = 50, tol: float = 1e-6,
                fix_first_mean: bool = True) -> Mixture:
    """EM fit of a 1-D Gaussian mixture to residuals ``z`` (N,) of classes ``cls`` (N,) int
    (default one class), from ``start``: means and spreads shared, component weights per
    class (the class-conditional share of each error kind, e.g. NLOS given a C/N0 band).

    ``fix_first_mean``: the line-of-sight component keeps mean 0 (an unbiased LOS error;
    otherwise a common offset of all residuals would be absorbed by it and the receiver
    clock alike, a gauge freedom of the pseudorange model). Spreads are floored at
    :data:`_MIN_SPREAD`, weights at 1e-6. Stops when the mean negative log-likelihood changes
    by less than ``tol``.
    """
    z = np.asarray(z, dtype=float)
    cls = np.zeros(z.size, dtype=np.int64) if cls is None else np.asarray(cls, dtype=np.int64)
    ok = np.isfinite(z)
    z, cls = z[ok], cls[ok]
    mix = start
    n_cls, n_comp = np.atleast_2d(start.weight).shape
    if z.size < 3 * n_comp:
        return mix
    last = np.inf
    onehot = np.zeros((z.size, n_cls))
    onehot[np.arange(z.size), cls] = 1.0
    for _ in range(iterations):
        g = mix.responsibilities(z, cls)
        n = g.sum(axis=0) + 1e-12
        mean = (g * z[:, None]).sum(axis=0) / n
        if fix_first_mean:
            mean[0] = 0.0
        var = (g * (z[:, None] - mean) ** 2).sum(axis=0) / n
        nc = onehot.T @ g + 1e-6  # (C, J) soft counts per class
        mix = Mixture(weight=nc / nc.sum(axis=1, keepdims=True), mean=mean,
                      spread=np.maximum(np.sqrt(var), _MIN_SPREAD))
        nll = mix.neg_log_likelihood(z, cls)
        if abs(last - nll) < tol:
            break
        last = nll
    return mix
