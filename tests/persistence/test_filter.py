"""The persistence filter against an independent brute force, in extremes, and its error paths."""

from __future__ import annotations

import math
import os
from decimal import Decimal, localcontext
from pathlib import Path

import numpy as np
import pytest

import presist.persistence.filter as filter_module
from presist.persistence.filter import FilterBank, PersistenceFilter
from presist.persistence.weibull import weibull_from_quantiles

Obs = tuple[bool, float, float, float]  # (detected, t, p_miss, p_false)


def brute_force(k: float, lam: float, t0: float, obs: list[Obs], t_query: float) -> tuple[float, float]:
    """p(X_t = 1 | Y) and log p(Y) straight from the definition, in 60-digit decimals.

    Enumerate the intervals [t_i, t_{i+1}) the survival time can end in (t_0 = t0,
    t_{N+1} = inf), weight each interval's likelihood by its prior mass, sum.
    """
    with localcontext() as ctx:
        ctx.prec = 60
        ctx.Emin, ctx.Emax = -(10**12), 10**12
        D = Decimal

        def S(t: float) -> Decimal:
            return (-(((D(t) - D(t0)) / D(lam)) ** D(k))).exp()

        n = len(obs)
        present = [D(1) - D(pm) if y else D(pm) for y, _, pm, _ in obs]
        absent = [D(pf) if y else D(1) - D(pf) for y, _, _, pf in obs]
        bounds = [S(t0)] + [S(t) for _, t, _, _ in obs] + [D(0)]
        evidence = D(0)
        for i in range(n + 1):  # survival ends in [t_i, t_{i+1})
            lik = D(1)
            for j in range(n):  # observation j+1 sees the feature iff j + 1 <= i
                lik *= present[j] if j < i else absent[j]
            evidence += lik * (bounds[i] - bounds[i + 1])
        lik_all = D(1)
        for p in present:
            lik_all *= p
        return float(lik_all * S(t_query) / evidence), float(evidence.ln())


def random_case(rng: np.random.Generator, n_obs: int) -> tuple[float, float, float, list[Obs]]:
    k = float(rng.uniform(0.3, 4.0))
    lam = float(np.exp(rng.uniform(0.0, 7.0)))
    t0 = float(rng.uniform(-100.0, 100.0))
    gaps = rng.exponential(lam / 3.0, n_obs)
    gaps[rng.random(n_obs) < 0.2] = 0.0  # repeated times
    if n_obs and rng.random() < 0.5:
        gaps[0] = 0.0  # an observation at t0
    times = t0 + np.cumsum(gaps)
    obs = [
        (bool(rng.random() < 0.6), float(t), float(rng.uniform(0.01, 0.5)), float(rng.uniform(0.01, 0.5)))
        for t in times
    ]
    return k, lam, t0, obs


def run_filter(k: float, lam: float, t0: float, obs: list[Obs]) -> PersistenceFilter:
    f = PersistenceFilter(k, lam, t0)
    for y, t, pm, pf in obs:
        f.update(y, t, pm, pf)
    return f


# ---------------------------------------------------------------------------- correctness
def test_matches_brute_force_on_random_sequences() -> None:
    rng = np.random.default_rng(20160516)
    worst = 0.0
    for case in range(120):
        k, lam, t0, obs = random_case(rng, int(rng.integers(0, 16)))
        f = PersistenceFilter(k, lam, t0)
        for n in range(len(obs) + 1):
            if n:
                f.update(*obs[n - 1])
            if n % 4 and n != len(obs):
                continue  # check a few prefixes, not all, to stay fast
            last = obs[n - 1][1] if n else t0
            for dt in (0.0, float(rng.exponential(lam))):
                want, log_ev = brute_force(k, lam, t0, obs[:n], last + dt)
                got = f.predict(last + dt)
                worst = max(worst, abs(got - want))
                assert got == pytest.approx(want, abs=1e-9), (case, n, dt)
            assert f.log_evidence == pytest.approx(log_ev, abs=1e-9)
            assert f.n_obs == n and f.last_time == last
    assert worst < 1e-9


def test_paper_three_observation_hand_case() -> None:
    # Exponential prior (Weibull k = 1): S(t) = exp(-t / lam); y = 0, 1, 0 at t = 1, 2, 3.
    lam, pm, pf = 2.0, 0.2, 0.1
    S = lambda t: math.exp(-t / lam)  # noqa: E731
    pres = {0: pm, 1: 1 - pm}  # p(y | present)
    absn = {0: 1 - pf, 1: pf}  # p(y | absent)
    evidence = (
        absn[0] * absn[1] * absn[0] * (1 - S(1))  # gone before t = 1
        + pres[0] * absn[1] * absn[0] * (S(1) - S(2))  # gone in [1, 2)
        + pres[0] * pres[1] * absn[0] * (S(2) - S(3))  # gone in [2, 3)
        + pres[0] * pres[1] * pres[0] * S(3)  # still there at 3
    )
    f = PersistenceFilter(1.0, lam, 0.0)
    for y, t in ((False, 1.0), (True, 2.0), (False, 3.0)):
        f.update(y, t, pm, pf)
    for t in (3.0, 4.5, 10.0):
        want = pres[0] * pres[1] * pres[0] * S(t) / evidence
        assert f.predict(t) == pytest.approx(want, abs=1e-12)
    assert f.log_evidence == pytest.approx(math.log(evidence), abs=1e-12)
    lower = evidence - pres[0] * pres[1] * pres[0] * S(3)
    assert f.log_lower == pytest.approx(math.log(lower), abs=1e-12)
    assert f.log_lik == pytest.approx(math.log(pm * (1 - pm) * pm), abs=1e-12)


def test_observations_at_t0_and_same_time() -> None:
    f = PersistenceFilter(1.5, 10.0, t0=5.0)
    for y in (True, False, True, False):
        f.update(y, 5.0, 0.3, 0.2)  # at t0: the feature is there for sure (T > 0)
    assert f.predict(5.0) == pytest.approx(1.0, abs=1e-15)
    assert f.predict(15.0) == pytest.approx(math.exp(-1.0), abs=1e-12)  # back to the prior
    assert f.log_lower < -690.0  # Lambda = 0 (no survival time ends before t0)
    obs = [(True, 5.0, 0.3, 0.2)] * 4 + [(False, 9.0, 0.3, 0.2), (False, 9.0, 0.3, 0.2), (True, 9.0, 0.1, 0.4)]
    f = run_filter(1.5, 10.0, 5.0, obs)
    want, _ = brute_force(1.5, 10.0, 5.0, obs, 12.0)
    assert f.predict(12.0) == pytest.approx(want, abs=1e-12)


def test_no_observations_gives_prior() -> None:
    k, lam = weibull_from_quantiles(60.0, 600.0)
    bank = FilterBank(k, lam, t0=np.array([0.0, 100.0, 1000.0]))
    t = np.array([60.0, 700.0, 1000.0])
    np.testing.assert_allclose(bank.predict(t), [0.75, 0.25, 1.0], rtol=1e-12)
    np.testing.assert_allclose(bank.prior_survival(t), [0.75, 0.25, 1.0], rtol=1e-12)
    np.testing.assert_array_equal(bank.log_evidence, 0.0)


# ---------------------------------------------------------------------------- extremes
def test_underflowed_prior() -> None:
    # lam tiny next to t: S(t) = exp(-1e8) at the first observation, far below 1e-300.
    k, lam = 2.0, 0.1
    obs = [(True, 1000.0 + i, 0.1, 0.05) for i in range(5)] + [(False, 2000.0, 0.1, 0.05)]
    f = PersistenceFilter(k, lam, 0.0)
    for o in obs:
        f.update(*o)
        p = f.predict(o[1])
        assert math.isfinite(p) and 0.0 <= p <= 1.0
        assert math.isfinite(f.log_evidence) and math.isfinite(f.log_ratio)
    want, log_ev = brute_force(k, lam, 0.0, obs, 2500.0)
    assert f.predict(2500.0) == pytest.approx(want, abs=1e-9)
    assert f.log_evidence == pytest.approx(log_ev, abs=1e-9)
    # Even a sharp prior (k = 50) evaluated 1e9 s out keeps everything finite.
    g = PersistenceFilter(50.0, 1.0, 0.0)
    g.update(True, 1e9, 0.2, 0.1)
    assert 0.0 <= g.predict(2e9) <= 1e-300


def test_near_perfect_detector_many_observations_long_horizon() -> None:
    pm = pf = 1e-6
    k, lam = 1.0, 1e5
    times = np.linspace(0.0, 2e5, 250)
    obs = [(True, float(t), pm, pf) for t in times]
    f = run_filter(k, lam, 0.0, obs)
    t_last = float(times[-1])
    p_last = f.predict(t_last)
    # 250 near-certain detections: present at t_last, decaying with the prior shape after it.
    assert p_last == pytest.approx(1.0, abs=1e-6)
    assert f.predict(t_last + lam) == pytest.approx(p_last * math.exp(-1.0), rel=1e-6)
    want, log_ev = brute_force(k, lam, 0.0, obs, t_last + 1e3)
    assert f.predict(t_last + 1e3) == pytest.approx(want, abs=1e-9)
    assert f.log_evidence == pytest.approx(log_ev, abs=1e-9)
    # One miss after them lowers the belief, by the brute force's amount.
    before = f.predict(t_last + 10.0)
    f.update(False, t_last + 10.0, pm, pf)
    after = f.predict(t_last + 10.0)
    want, _ = brute_force(k, lam, 0.0, obs + [(False, t_last + 10.0, pm, pf)], t_last + 10.0)
    assert after < before and after == pytest.approx(want, abs=1e-9)
    # A billion seconds out: finite, in [0, 1], and gone.
    far = f.predict(1e9)
    assert math.isfinite(far) and 0.0 <= far < 1e-300
    assert np.isfinite(f.bank.log_lower).all() and np.isfinite(f.bank.log_evidence).all()


def test_near_perfect_detector_mixed_sequence_against_brute_force() -> None:
    rng = np.random.default_rng(7)
    times = np.sort(rng.uniform(0.0, 5e4, 60))
    times[10:14] = times[10]
    obs = [(bool(i < 40 or rng.random() < 0.2), float(t), 1e-6, 1e-6) for i, t in enumerate(times)]
    f = run_filter(0.8, 3e4, 0.0, obs)
    for dt in (0.0, 1e3, 1e5):
        want, _ = brute_force(0.8, 3e4, 0.0, obs, float(times[-1]) + dt)
        assert f.predict(float(times[-1]) + dt) == pytest.approx(want, abs=1e-9)


def test_bank_extremes_stay_in_unit_interval() -> None:
    rng = np.random.default_rng(11)
    n = 400
    k = np.exp(rng.uniform(-2.0, 4.0, n))  # 0.14 .. 55
    lam = np.exp(rng.uniform(-5.0, 15.0, n))
    bank = FilterBank(k, lam, 0.0)
    t = np.zeros(n)
    for _ in range(30):
        t = t + np.exp(rng.uniform(-3.0, 20.0, n))
        pm = np.exp(rng.uniform(np.log(1e-12), np.log(0.9), n))
        pf = np.exp(rng.uniform(np.log(1e-12), np.log(0.9), n))
        bank.update(None, rng.random(n) < 0.5, t, pm, pf)
        p = bank.predict(t)
        assert np.isfinite(p).all() and (p >= 0).all() and (p <= 1).all()
        assert np.isfinite(bank.log_ratio).all() and np.isfinite(bank.log_evidence).all()
        assert not np.isnan(bank.log_lower).any()
    p = bank.predict(t.max() + 1e9)
    assert np.isfinite(p).all() and (p >= 0).all() and (p <= 1).all()


# ---------------------------------------------------------------------------- bank
def test_bank_matches_scalar_filters() -> None:
    rng = np.random.default_rng(5)
    n = 40
    k = rng.uniform(0.5, 3.0, n)
    lam = rng.uniform(10.0, 1000.0, n)
    t0 = rng.uniform(0.0, 50.0, n)
    bank = FilterBank(k, lam, t0)
    singles = [PersistenceFilter(float(k[i]), float(lam[i]), float(t0[i])) for i in range(n)]
    t = t0.copy()
    for step in range(12):
        t = t + rng.exponential(100.0, n) * (rng.random(n) < 0.8)
        det = rng.random(n) < 0.6
        pm = rng.uniform(0.05, 0.4, n)
        pf = 0.1 if step % 2 else rng.uniform(0.01, 0.3, n)
        bank.update(None, det, t, pm, pf)
        for i, f in enumerate(singles):
            f.update(bool(det[i]), float(t[i]), float(pm[i]), float(pf if np.isscalar(pf) else pf[i]))
    # One outcome for all, per-filter rates (another code path).
    t = t + 10.0
    pm = rng.uniform(0.05, 0.4, n)
    bank.update(None, True, t, pm, 0.2)
    for i, f in enumerate(singles):
        f.update(True, float(t[i]), float(pm[i]), 0.2)
    tq = t + 123.0
    want = np.array([f.predict(float(tq[i])) for i, f in enumerate(singles)])
    np.testing.assert_allclose(bank.predict(tq), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bank.log_evidence, [f.log_evidence for f in singles], atol=1e-12)
    np.testing.assert_allclose(bank.log_lik, [f.log_lik for f in singles], atol=1e-12)
    np.testing.assert_array_equal(bank.n_obs, 13)
    np.testing.assert_array_equal(bank.last_time, t)
    # Subsets, single indices and slices read the same numbers.
    idx = np.array([7, 3, 3, 39])
    np.testing.assert_allclose(bank.predict(tq[idx], idx), want[idx], atol=1e-12)
    assert bank.predict(float(tq[5]), 5).shape == ()
    assert float(bank.predict(float(tq[5]), 5)) == pytest.approx(want[5], abs=1e-12)
    np.testing.assert_allclose(bank.predict(tq[10:20], slice(10, 20)), want[10:20], atol=1e-12)
    np.testing.assert_allclose(bank.predict(tq[::3], slice(None, None, 3)), want[::3], atol=1e-12)
    np.testing.assert_allclose(bank.subset(idx).predict(tq[idx]), want[idx], atol=1e-12)
    both = FilterBank.concat([bank.subset(slice(0, 20)), bank.subset(slice(20, None))])
    np.testing.assert_allclose(both.predict(tq), want, atol=1e-12)


@pytest.mark.parametrize("block", [3, 1 << 15])
def test_multi_index_update_with_duplicates_equals_sequential(monkeypatch: pytest.MonkeyPatch, block: int) -> None:
    # A small block makes the blocked loops and the sort-by-index path run on a small bank.
    monkeypatch.setattr(filter_module, "_BLOCK", block)
    rng = np.random.default_rng(9)
    n = 12
    k, lam = rng.uniform(0.5, 2.0, n), rng.uniform(5.0, 50.0, n)
    bank = FilterBank(k, lam, 0.0)
    singles = [PersistenceFilter(float(k[i]), float(lam[i])) for i in range(n)]
    clock = np.zeros(n)
    for _ in range(6):
        idx = rng.integers(0, n, 25)  # many repeats, unsorted
        det = rng.random(25) < 0.5
        pm = rng.uniform(0.05, 0.3, 25)
        t = np.empty(25)
        for j, i in enumerate(idx):  # per filter, times increase in call order
            clock[i] += float(rng.choice([0.0, rng.exponential(10.0)]))
            t[j] = clock[i]
        bank.update(idx, det, t, pm, 0.1)
        for j, i in enumerate(idx):
            singles[i].update(bool(det[j]), float(t[j]), float(pm[j]), 0.1)
        perm = rng.permutation(n)
        bank.update(perm, det[:n], clock[perm], 0.2, 0.1)  # distinct, unsorted
        for j, i in enumerate(perm):
            singles[i].update(bool(det[j]), float(clock[i]), 0.2, 0.1)
    tq = clock + 5.0
    want = [f.predict(float(tq[i])) for i, f in enumerate(singles)]
    np.testing.assert_allclose(bank.predict(tq), want, atol=1e-12)
    perm = rng.permutation(n)
    np.testing.assert_allclose(bank.predict(tq[perm], perm), np.array(want)[perm], atol=1e-12)
    np.testing.assert_array_equal(bank.n_obs, [f.n_obs for f in singles])


def test_save_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    bank = FilterBank.from_quantiles(rng.uniform(10, 100, 30), rng.uniform(200, 900, 30), rng.uniform(0, 5, 30))
    t = np.full(30, 10.0)
    for _ in range(4):
        t = t + rng.uniform(0, 50, 30)
        bank.update(None, rng.random(30) < 0.5, t, 0.2, 0.1)
    path = tmp_path / "bank.npz"
    bank.save(path)
    assert sorted(os.listdir(tmp_path)) == ["bank.npz"]  # no temp file left behind
    loaded = FilterBank.load(path)
    for name in ("k", "lam", "t0", "log_lik", "log_ratio", "last_time", "n_obs"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(bank, name))
        assert getattr(loaded, name).dtype == getattr(bank, name).dtype
    np.testing.assert_array_equal(loaded.log_evidence, bank.log_evidence)
    for b in (bank, loaded):
        b.update(np.arange(0, 30, 2), False, t[::2] + 7.0, 0.3, 0.05)
    np.testing.assert_array_equal(loaded.predict(t + 100.0), bank.predict(t + 100.0))
    with np.load(path, allow_pickle=False) as data:  # plain arrays only
        assert "log_ratio" in data.files and data["format"].dtype.kind == "U"


def test_load_rejects_bad_files(tmp_path: Path) -> None:
    bank = FilterBank(1.0, 10.0, 0.0, n=3)
    arrays = bank.to_arrays()
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a presist filter bank"):
        FilterBank.load(foreign)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="garbage.npz: not a readable"):
        FilterBank.load(garbage)
    missing = tmp_path / "missing.npz"
    np.savez(missing, format=np.array("presist.FilterBank"), version=np.array(1),
             **{k: v for k, v in arrays.items() if k != "log_ratio"})
    with pytest.raises(ValueError, match=r"missing.npz: missing filter bank field\(s\) \['log_ratio'\]"):
        FilterBank.load(missing)
    bad = dict(arrays, lam=np.array([1.0, -2.0, 3.0]))
    with pytest.raises(ValueError, match="lam must be finite and > 0.*first at index 1"):
        FilterBank.from_arrays(bad, source="x.npz")
    with pytest.raises(ValueError, match="mismatched array lengths"):
        FilterBank.from_arrays(dict(arrays, t0=np.zeros(4)))
    with pytest.raises(ValueError, match="last_time must be finite and >= t0"):
        FilterBank.from_arrays(dict(arrays, last_time=np.array([0.0, -1.0, 0.0])))
    with pytest.raises(ValueError, match="version"):
        p = tmp_path / "v9.npz"
        np.savez(p, format=np.array("presist.FilterBank"), version=np.array(9), **arrays)
        FilterBank.load(p)
    with pytest.raises(FileNotFoundError):
        FilterBank.load(tmp_path / "nope.npz")


def test_state_arrays_are_read_only() -> None:
    bank = FilterBank(1.0, 10.0, n=4)
    for name in ("k", "lam", "t0", "log_lik", "log_ratio", "last_time", "n_obs"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(bank, name)[0] = 1
    assert len(bank) == 4 and "n=4" in repr(bank)


# ---------------------------------------------------------------------------- errors
def test_rate_errors_name_the_filter() -> None:
    bank = FilterBank(1.0, 10.0, n=5)
    for bad in (0.0, 1.0, -0.1, 1.5, math.nan, math.inf, 1e-320):
        with pytest.raises(ValueError, match="p_miss=.* must be in \\(0, 1\\)"):
            bank.update(None, True, 1.0, bad, 0.1)
        with pytest.raises(ValueError, match="p_false=.* must be in \\(0, 1\\)"):
            bank.update(None, True, 1.0, 0.1, bad)
    with pytest.raises(ValueError, match=r"p_miss must be in \(0, 1\).*2 bad, first at filter 3 \(p_miss=1.0\)"):
        bank.update(np.array([0, 2, 3, 4]), True, 1.0, np.array([0.1, 0.2, 1.0, 0.0]), 0.1)
    np.testing.assert_array_equal(bank.n_obs, 0)  # nothing applied


def test_time_errors() -> None:
    bank = FilterBank(1.0, 10.0, t0=np.array([0.0, 5.0, 5.0]))
    with pytest.raises(ValueError, match="first at filter 1: t=4.0 is before the filter's t0"):
        bank.update(None, True, 4.0, 0.1, 0.1)
    bank.update(None, True, np.array([1.0, 6.0, 8.0]), 0.1, 0.1)
    with pytest.raises(ValueError, match="first at filter 2: t=7.0 is before the filter's last observation time"):
        bank.update(None, True, 7.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="first at filter 0: t=0.5"):
        bank.predict(np.array([0.5, 6.0, 8.0]))
    with pytest.raises(ValueError, match="t=5.0 is before"):
        bank.predict(5.0, 1)
    with pytest.raises(ValueError, match="is not finite"):
        bank.update(None, True, np.array([2.0, math.nan, 9.0]), 0.1, 0.1)
    with pytest.raises(ValueError, match="is not finite"):
        bank.predict(math.inf)
    # A filter named twice in one call must not go back in time.
    before = bank.log_ratio.copy()
    with pytest.raises(ValueError, match="earlier observation of this filter at position 0.*position 2 of the call"):
        bank.update(np.array([0, 1, 0]), True, np.array([3.0, 9.0, 2.0]), 0.1, 0.1)
    np.testing.assert_array_equal(bank.log_ratio, before)
    np.testing.assert_array_equal(bank.last_time, [1.0, 6.0, 8.0])
    # Predicting for some filters only needs their own times to be late enough.
    assert 0.0 < float(bank.predict(1.5, 0)) < 1.0
    f = PersistenceFilter(1.0, 10.0, 2.0)
    with pytest.raises(ValueError, match="before the filter's t0"):
        f.predict(1.0)


def test_shape_index_and_input_errors() -> None:
    bank = FilterBank(1.0, 10.0, n=5)
    with pytest.raises(ValueError, match=r"mismatched array lengths: t has shape \(3,\) but the index selects 5"):
        bank.update(None, True, np.ones(3), 0.1, 0.1)
    with pytest.raises(ValueError, match="detected has shape"):
        bank.update(np.array([1, 2]), np.array([True, False, True]), 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="p_false has shape"):
        bank.update(slice(0, 2), True, 1.0, 0.1, np.full(5, 0.1))
    with pytest.raises(ValueError, match="index 5 out of range for a bank of 5"):
        bank.update(5, True, 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match=r"out of range.*first at position 1 \(index -1\)"):
        bank.predict(1.0, np.array([0, -1, 7]))
    with pytest.raises(ValueError, match="boolean index must have shape"):
        bank.predict(1.0, np.array([True, False]))
    with pytest.raises(ValueError, match="index must be None, a slice"):
        bank.predict(1.0, np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="detected must be booleans"):
        bank.update(None, np.array([0, 1, 2, 0, 1]), 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="detected must be booleans"):
        bank.update(None, np.full(5, 0.5), 1.0, 0.1, 0.1)
    with pytest.raises(ValueError, match="mismatched array lengths"):
        FilterBank(np.ones(3), np.ones(4), 0.0)
    with pytest.raises(ValueError, match="k must be finite and > 0.*first at index 1"):
        FilterBank(np.array([1.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="t0 must be finite"):
        FilterBank(1.0, 1.0, math.nan)
    with pytest.raises(ValueError, match="must be a scalar"):
        PersistenceFilter(np.ones(2), 1.0)  # type: ignore[arg-type]
    # Integers 0/1 and a boolean mask are fine.
    bank.update(np.array([True, False, True, False, False]), np.array([1, 0]), 1.0, 0.1, 0.1)
    np.testing.assert_array_equal(bank.n_obs, [1, 0, 1, 0, 0])
    bank.update(np.array([], dtype=int), True, 0.0, 0.1, 0.1)  # empty selection: no-op
    assert bank.predict(2.0, np.array([], dtype=int)).shape == (0,)


def test_predict_clamped_accepts_slices_and_boolean_masks() -> None:
    bank = FilterBank.from_quantiles(np.array([60.0, 600.0, 6000.0]), np.array([600.0, 6000.0, 60000.0]), t0=np.zeros(3))
    bank.update(np.array([2]), np.array([True]), np.array([5000.0]), 0.1, 0.05)
    full = bank.predict_clamped(100.0)
    np.testing.assert_array_equal(bank.predict_clamped(100.0, slice(1, 3)), full[1:3])
    np.testing.assert_array_equal(bank.predict_clamped(100.0, np.array([True, False, True])), full[[0, 2]])
    # row 2 was seen at 5000 s, so asking at 100 s gives its posterior at 5000 s, not an error
    assert full[2] == bank.predict(5000.0, np.array([2]))[0]


def test_state_snapshot_undoes_later_observations():
    """set_state(state()) puts filters back to before their later observations, exactly: what the
    evidence loop's session fold uses to replace a session's effective observation."""
    from presist.persistence.filter import FilterBank

    bank = FilterBank([1.2, 0.8, 2.0], [5.0, 9.0, 3.0], 0.0)
    bank.update(None, [True, False, True], 1.0, 0.3, 0.1)
    ref = bank.copy()
    rows = np.array([2, 0])
    snap = bank.state(rows)
    bank.update(rows, [False, False], 2.0, 0.4, 0.2)
    bank.update(rows, [True, False], 2.5, 0.4, 0.2)
    bank.set_state(rows, snap)
    for k, v in ref.to_arrays().items():
        np.testing.assert_array_equal(bank.to_arrays()[k], v, err_msg=k)
    bank.update(rows, [False, False], 2.0, 0.4, 0.2)  # and observations go on from there
    with pytest.raises(ValueError, match="more than once"):
        bank.set_state(np.array([1, 1]), bank.state(np.array([1, 1])))
    with pytest.raises(ValueError, match="shape"):
        bank.set_state(rows, bank.state(np.array([1])))


def test_fold_session_looks_counts_correlated_looks_by_their_design_effect():
    """A session's n looks at a point fold into one observation with the evidence of
    n / (1 + (n - 1) rho) looks: three equal misses at rho 0.25 weigh as two independent misses,
    at rho 0 as three (the same posterior as updating look by look), at rho 1 as one; points looked
    at once keep their single look's likelihoods, and the observation sits at the last look."""
    from presist.persistence.filter import fold_session_looks

    k, lam = [1.0, 1.0], [50.0, 50.0]
    rows, det, t = [0, 1, 0, 0], [False, True, False, False], [10.0, 10.1, 10.2, 10.3]
    for rho, n_eff in ((0.25, 2), (0.0, 3), (1.0, 1)):
        r, tt, pm, pf = fold_session_looks(rows, det, t, 0.4, 0.1, rho)
        np.testing.assert_array_equal(r, [0, 1])
        np.testing.assert_allclose(tt, [10.3, 10.1])
        folded = FilterBank(k, lam, 0.0)
        folded.update(r, True, tt, pm, pf)
        ref = FilterBank(k, lam, 0.0)
        for j in range(n_eff):
            ref.update(0, False, 10.3, 0.4, 0.1)
        ref.update(1, True, 10.1, 0.4, 0.1)
        np.testing.assert_allclose(folded.predict_clamped(11.0), ref.predict_clamped(11.0), rtol=1e-9)
    # Detections and misses mixed, rho 0: the product of the looks' likelihood ratios.
    r, tt, pm, pf = fold_session_looks([4, 4, 4], [True, True, False], 5.0, [0.3, 0.5, 0.6], 0.2, 0.0)
    lr = (0.7 / 0.2) * (0.5 / 0.2) * (0.6 / 0.8)
    assert r.tolist() == [4] and math.isclose((1 - pm[0]) / pf[0], lr, rel_tol=1e-12)
    assert max(1 - pm[0], pf[0]) == pytest.approx(0.5)  # scaled: no underflow for long sessions
    r, tt, pm, pf = fold_session_looks(np.zeros(4000, np.int64), True, 1.0, 0.1, 0.01, 0.0)
    assert 0 < pf[0] < 1 and pm[0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="rho"):
        fold_session_looks([0], True, 1.0, 0.2, 0.1, 1.5)
    with pytest.raises(ValueError, match="p_miss"):
        fold_session_looks([0], True, 1.0, 1.0, 0.1, 0.0)
    assert fold_session_looks([], True, 1.0, 0.2, 0.1, 0.3)[0].size == 0
