"""EM fits of interval-censored survival laws (persistence.incontext) on samples of known laws."""
from __future__ import annotations

import numpy as np
import pytest

from presist.persistence.incontext import fit_mixture


def _looked(life: np.ndarray, every: float, until: float) -> tuple[np.ndarray, np.ndarray]:
    """Lives seen only at looks every `every` s up to `until`: (last look present, first look gone or inf)."""
    looks = np.arange(0.0, until + 1e-9, every)
    i = np.searchsorted(looks, life)  # first look at or after the departure
    hi = np.where(i < len(looks), looks[np.minimum(i, len(looks) - 1)], np.inf)
    lo = np.where(np.isinf(hi), looks[-1], looks[np.maximum(i - 1, 0)])
    return lo, hi


def test_exponential_rate_from_censored_looks():
    rng = np.random.default_rng(0)
    lo, hi = _looked(rng.exponential(1000.0, 4000), every=300.0, until=3000.0)
    assert np.isinf(hi).mean() > 0.03  # some still there at the end: right-censored
    m = fit_mixture(lo, hi, "exponential", 1)
    assert 1.0 / m.rate[0] == pytest.approx(1000.0, rel=0.05)
    assert m.survival(np.array([1000.0]))[0] == pytest.approx(np.exp(-1.0), abs=0.02)


def test_lognormal_mixture_finds_both_modes():
    rng = np.random.default_rng(1)
    n = 4000
    short = rng.random(n) < 0.4
    life = np.where(short, np.exp(rng.normal(np.log(300.0), 0.5, n)), np.exp(rng.normal(np.log(30000.0), 0.7, n)))
    lo, hi = _looked(life, every=120.0, until=2e5)
    one = fit_mixture(lo, hi, "lognormal", 1)
    two = fit_mixture(lo, hi, "lognormal", 2)
    assert two.log_lik > one.log_lik + 100  # the second mode is real
    order = np.argsort(two.mu)
    assert np.exp(two.mu[order]) == pytest.approx([300.0, 30000.0], rel=0.1)
    assert two.weights[order][0] == pytest.approx(0.4, abs=0.03)
    t = np.array([100.0, 1000.0, 30000.0])
    assert two.survival(t) == pytest.approx([np.mean(life > x) for x in t], abs=0.02)
    # seen still there after 10 min: the short mode is almost ruled out
    assert two.conditional(np.array([30000.0]), 600.0)[0] == pytest.approx(
        np.mean(life > 30000.0) / np.mean(life > 600.0), abs=0.03)


def test_bad_intervals_are_refused():
    with pytest.raises(ValueError, match="lo < hi"):
        fit_mixture(np.array([5.0]), np.array([5.0]))
    with pytest.raises(ValueError, match="family"):
        fit_mixture(np.array([0.0]), np.array([1.0]), "weibull")


def test_posterior_after_looks_is_the_filter_for_a_weibull_law():
    """The survival-law-agnostic posterior (every in-context and zero-shot row of the comparison
    sees the same looks through it) agrees with FilterBank on Weibull priors, padded looks count
    for nothing, and a look that saw the object gone pulls the belief down."""
    from presist.persistence.filter import FilterBank
    from presist.persistence.incontext import posterior_after_looks
    from presist.persistence.weibull import weibull_from_quantiles

    k, lam = weibull_from_quantiles(np.array([600.0, 3600.0]), np.array([4000.0, 86400.0]))
    looks = np.array([300.0, 600.0, 900.0, 1200.0])
    seen = np.array([[True, True, False, False], [True, True, True, True]])
    valid = np.array([[True, True, True, False], [True, True, True, True]])
    h = np.array([3600.0, 7200.0, 86400.0])
    S = lambda t, i: np.exp(-((t / lam[i]) ** k[i]))  # noqa: E731
    s_looks = np.stack([S(looks, 0), S(looks, 1)])
    s_h = np.stack([S(h, 0), S(h, 1)])
    got = posterior_after_looks(s_looks, s_h, seen, valid, 0.2, 0.05)
    for i in range(2):
        bank = FilterBank(k[i], lam[i], 0.0)
        bank.update(0, True, 0.0, 0.2, 0.05)  # the sighting
        for t, y, v in zip(looks, seen[i], valid[i]):
            if v:
                bank.update(0, bool(y), float(t), 0.2, 0.05)
        want = [float(bank.predict(float(x), 0)) for x in h]
        np.testing.assert_allclose(got[i], want, rtol=1e-9)
    assert got[0, 0] < got[1, 0]
