"""In-context survival baselines: exponential / log-normal laws and their mixtures, fitted by EM.

The paper's PKLot comparison (after Perpetua, Saavedra-Ruiz et al.): instead of predicting a
prior from one image, learn the remaining-life law of a class from its own history in the
place. The data are interval-censored remaining lives: an object sighted at t was last seen
present at t + lo and first seen gone at t + hi (hi = inf: still there when the history
ends), so the law is fitted by EM on the complete-data likelihood, whose E-step needs only
the conditional moments of the life inside (lo, hi]:

* exponential, rate mu: E[T | lo < T <= hi] = lo + 1/mu - D e^(-mu D) / (1 - e^(-mu D)), D = hi - lo,
  and the M-step mu = sum(r) / sum(r E[T]);
* log-normal, log T ~ N(m, s^2): the truncated-normal mean and second moment of log T on
  (log lo, log hi], and the M-step the weighted mean / variance of those.

A mixture of K components adds responsibilities r_ij proportional to w_j P_j(lo_i < T <= hi_i).
A filter on such a law that has seen the object still present d after the sighting predicts
S(tau) / S(d) (:meth:`SurvivalMixture.conditional`). Pure numpy + scipy.special.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr

__all__ = ["FAMILIES", "SurvivalMixture", "fit_mixture", "posterior_after_looks"]

FAMILIES = ("exponential", "lognormal")
_LOG_TINY = -745.0  # log of the smallest positive double: where a likelihood underflows
_SIGMA_MIN = 0.05  # log-normal components narrower than 5 % in time are not resolvable from looks


def _log_diff_exp(la: NDArray[np.float64], lb: NDArray[np.float64]) -> NDArray[np.float64]:
    """log(e^la - e^lb) for la >= lb, exact where both are tiny (no 1 - S formed)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        d = lb - la
        out = la + np.log1p(-np.exp(np.minimum(d, 0.0)))
    return np.where(np.isneginf(lb), la, out)


def _log_prob_norm(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """log(Phi(b) - Phi(a)), a < b (infinite ends allowed), via the tail that does not round to 1."""
    upper = a > 0  # both in the right tail: Phi(-a) - Phi(-b)
    hi = np.where(upper, log_ndtr(-a), log_ndtr(b))
    lo = np.where(upper, log_ndtr(-b), log_ndtr(a))
    return _log_diff_exp(hi, lo)


def _phi_over(x: NDArray[np.float64], logz: NDArray[np.float64]) -> NDArray[np.float64]:
    """phi(x) / Z in log space (0 at infinite x)."""
    with np.errstate(over="ignore", invalid="ignore"):
        v = np.exp(-0.5 * x * x - 0.5 * np.log(2 * np.pi) - logz)
    return np.where(np.isfinite(x), v, 0.0)


@dataclass
class SurvivalMixture:
    """A K-component mixture of exponential (``rate``) or log-normal (``mu``, ``sigma`` of log T) laws."""

    family: str
    weights: NDArray[np.float64]
    rate: NDArray[np.float64] | None = None
    mu: NDArray[np.float64] | None = None
    sigma: NDArray[np.float64] | None = None
    log_lik: float = float("nan")
    n_iter: int = 0
    n_obs: int = 0

    def _log_s(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        """(..., K) log survival of each component at t >= 0."""
        t = np.asarray(t, np.float64)[..., None]
        if self.family == "exponential":
            return -self.rate * t
        with np.errstate(divide="ignore"):
            z = (np.log(t) - self.mu) / self.sigma
        return log_ndtr(-z)

    def survival(self, t: ArrayLike) -> NDArray[np.float64]:
        """S(t) = sum_j w_j S_j(t)."""
        return np.exp(self._log_s(np.asarray(t, np.float64))) @ self.weights

    def conditional(self, tau: ArrayLike, d: ArrayLike) -> NDArray[np.float64]:
        """S(tau) / S(d): P(present at tau | present at d <= tau), broadcast over tau and d."""
        tau, d = np.broadcast_arrays(np.asarray(tau, np.float64), np.asarray(d, np.float64))
        ls_tau = self._log_s(tau) + np.log(np.maximum(self.weights, 1e-300))
        ls_d = self._log_s(d) + np.log(np.maximum(self.weights, 1e-300))
        from scipy.special import logsumexp

        return np.exp(np.minimum(logsumexp(ls_tau, axis=-1) - logsumexp(ls_d, axis=-1), 0.0))

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"family": self.family, "weights": self.weights.round(5).tolist(),
                             "log_lik": self.log_lik, "n_iter": self.n_iter, "n_obs": self.n_obs}
        if self.family == "exponential":
            d["mean_s"] = (1.0 / self.rate).round(1).tolist()
        else:
            d["median_s"] = np.exp(self.mu).round(1).tolist()
            d["sigma"] = self.sigma.round(4).tolist()
        return d


def _component_terms(model: SurvivalMixture, lo: NDArray[np.float64], hi: NDArray[np.float64]):
    """(log P_j(lo < T <= hi), E_j[stat], E_j[stat^2] or None), each (n, K)."""
    lo2, hi2 = lo[:, None], hi[:, None]
    if model.family == "exponential":
        mu = model.rate[None, :]
        span = hi2 - lo2
        with np.errstate(over="ignore", invalid="ignore"):
            x = mu * span
            logp = -mu * lo2 + np.where(np.isinf(span), 0.0, np.log(-np.expm1(-np.where(np.isinf(x), 1.0, x))))
            logp = np.where(np.isinf(span), -mu * lo2, logp)
            # D e^{-mu D} / (1 - e^{-mu D}) = D / expm1(mu D); -> 1/mu as D -> 0, 0 as D -> inf
            corr = np.where(np.isinf(span), 0.0, np.where(x < 1e-8, 1.0 / mu - span / 2, span / np.expm1(np.minimum(x, 700.0))))
        return logp, lo2 + 1.0 / mu - corr, None
    m, s = model.mu[None, :], model.sigma[None, :]
    with np.errstate(divide="ignore"):
        a = (np.log(lo2) - m) / s
        b = (np.log(hi2) - m) / s
    logz = _log_prob_norm(np.broadcast_to(a, (len(lo), len(model.mu))), np.broadcast_to(b, (len(lo), len(model.mu))))
    pa, pb = _phi_over(a, logz), _phi_over(b, logz)
    with np.errstate(invalid="ignore"):  # inf * 0 at infinite ends, replaced by 0
        apa = np.where(np.isfinite(a), a * pa, 0.0)
        bpb = np.where(np.isfinite(b), b * pb, 0.0)
    ez = pa - pb  # E[z], z = (log T - m) / s, on (a, b]
    ez2 = 1.0 + apa - bpb  # E[z^2]
    # an interval so far in a tail that Z underflows: put its mass at the near end
    bad = ~np.isfinite(logz) | (logz < _LOG_TINY)
    near = np.where(np.isfinite(a), a, b)
    ez = np.where(bad, near, ez)
    ez2 = np.where(bad, near * near, ez2)
    ex = m + s * ez
    ex2 = m * m + 2 * m * s * ez + s * s * ez2
    return np.maximum(logz, _LOG_TINY), ex, ex2


def _init(family: str, lo: NDArray[np.float64], hi: NDArray[np.float64], k: int) -> SurvivalMixture:
    """Components at spread quantiles of a rough life per observation (its interval's middle)."""
    mid = np.where(np.isinf(hi), np.maximum(2.0 * lo, 1.0), 0.5 * (lo + hi))
    mid = np.maximum(mid, 1.0)
    qs = np.quantile(np.log(mid), (np.arange(k) + 0.5) / k)
    w = np.full(k, 1.0 / k)
    if family == "exponential":
        return SurvivalMixture(family, w, rate=np.exp(-qs))
    sd = max(float(np.std(np.log(mid))) / k, 0.5)
    return SurvivalMixture(family, w, mu=qs.astype(np.float64), sigma=np.full(k, sd))


def fit_mixture(lo: ArrayLike, hi: ArrayLike, family: str = "exponential", k: int = 1,
                n_iter: int = 500, tol: float = 1e-7) -> SurvivalMixture:
    """EM fit of a K-component survival mixture to interval-censored lives lo < T <= hi (s).

    ``hi = inf``: right-censored (still there at the end of the history). Needs lo >= 0 and
    hi > lo. Stops when the mean log-likelihood gains less than ``tol`` per iteration.
    """
    if family not in FAMILIES:
        raise ValueError(f"family: one of {', '.join(FAMILIES)}, got {family!r}")
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or len(lo) == 0:
        raise ValueError(f"fit_mixture: lo and hi must be 1-D, of one non-zero length, got {lo.shape}, {hi.shape}")
    if (lo < 0).any() or not (hi > lo).all():
        raise ValueError("fit_mixture: need 0 <= lo < hi per observation (hi = inf: censored)")
    if k < 1:
        raise ValueError(f"fit_mixture: k must be >= 1, got {k}")
    model = _init(family, lo, hi, k)
    prev = -np.inf
    it = 0
    for it in range(1, n_iter + 1):
        logp, ex, ex2 = _component_terms(model, lo, hi)
        lw = logp + np.log(np.maximum(model.weights, 1e-300))[None, :]
        top = lw.max(axis=1, keepdims=True)
        ll_i = top[:, 0] + np.log(np.exp(lw - top).sum(axis=1))
        r = np.exp(lw - ll_i[:, None])
        ll = float(ll_i.mean())
        nk = np.maximum(r.sum(axis=0), 1e-12)
        model.weights = nk / nk.sum()
        if family == "exponential":
            model.rate = nk / np.maximum((r * ex).sum(axis=0), 1e-12)
        else:
            mu = (r * ex).sum(axis=0) / nk
            var = (r * (ex2 - 2 * mu[None, :] * ex + mu[None, :] ** 2)).sum(axis=0) / nk
            model.mu, model.sigma = mu, np.sqrt(np.maximum(var, _SIGMA_MIN ** 2))
        if ll - prev < tol:
            break
        prev = ll
    logp, _, _ = _component_terms(model, lo, hi)
    lw = logp + np.log(np.maximum(model.weights, 1e-300))[None, :]
    top = lw.max(axis=1, keepdims=True)
    model.log_lik = float((top[:, 0] + np.log(np.exp(lw - top).sum(axis=1))).sum())
    model.n_iter, model.n_obs = it, len(lo)
    return model


def posterior_after_looks(s_looks: ArrayLike, s_h: ArrayLike, seen: ArrayLike, valid: ArrayLike,
                          p_miss: float, p_false: float) -> NDArray[np.float64]:
    """P(present at each horizon | sighted at 0, then the looks) for any survival law: the
    persistence filter's posterior (Rosen et al.) with the law's S in place of a Weibull.

    Per query (rows): ``s_looks`` (n, m) = S at each look after the sighting (time order),
    ``seen`` (n, m) whether the look saw the object, ``valid`` (n, m) which looks exist (a
    query with fewer looks pads the rest; they count for nothing), ``s_h`` (n, H) = S at the
    horizons (after the last look). With k = the number of looks the object survived, the
    evidence is sum_k P(k) prod_{j<=k} p(y_j | present) prod_{j>k} p(y_j | absent), P(k) =
    S(tau_k) - S(tau_{k+1}) (S(tau_0) = 1 at the sighting, S(tau_{m+1}) = 0), and the
    posterior at tau_h is S(tau_h) prod_j p(y_j | present) / evidence. A Weibull law gives what
    ``FilterBank`` does with the same observations."""
    s = np.asarray(s_looks, np.float64)
    sh = np.asarray(s_h, np.float64)
    seen = np.asarray(seen, bool)
    valid = np.asarray(valid, bool)
    n, m = s.shape
    # padded looks: S unchanged and likelihood 1 (log 0), so they add no interval and no factor
    s = np.where(valid, s, np.nan)
    s = np.fmin.accumulate(np.where(np.isnan(s), np.inf, s), axis=1)
    s = np.where(np.isinf(s), 1.0, s)
    with np.errstate(divide="ignore"):
        la = np.where(valid, np.where(seen, np.log1p(-p_miss), np.log(p_miss)), 0.0)
        lb = np.where(valid, np.where(seen, np.log(p_false), np.log1p(-p_false)), 0.0)
        s_ext = np.concatenate([np.ones((n, 1)), s, np.zeros((n, 1))], axis=1)  # tau_0 .. tau_{m+1}
        lp = np.log(np.maximum(s_ext[:, :-1] - s_ext[:, 1:], 0.0))  # (n, m + 1): k = 0..m
        pre = np.concatenate([np.zeros((n, 1)), np.cumsum(la, axis=1)], axis=1)  # sum_{j<=k} la
        suf = np.concatenate([np.cumsum(lb[:, ::-1], axis=1)[:, ::-1], np.zeros((n, 1))], axis=1)  # sum_{j>k} lb
        lw = lp + pre + suf
        top = lw.max(axis=1, keepdims=True)
        log_ev = top[:, 0] + np.log(np.exp(lw - top).sum(axis=1))
        out = np.exp(np.log(np.maximum(sh, 0.0)) + pre[:, -1:] - log_ev[:, None])
    return np.clip(out, 0.0, 1.0)
