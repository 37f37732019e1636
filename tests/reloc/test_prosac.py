"""PROSAC in our EPnP RANSAC (reloc.prosac): the growth function, the non-randomness table, and
that the order is read (an order that marks the inliers cuts iterations, a random one does not)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from presist.reloc.prosac import ProsacState, growth_schedule, min_inliers_table, quality_order
from presist.reloc.ransac import RansacConfig, RansacConfigError, epnp_ransac, estimate_pose

F = 500.0


def problem(n: int = 300, w: float = 0.25, seed: int = 0):
    """n correspondences, a share w of them true (0.5 px noise), the rest anywhere in the image."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, (n, 3)) + [0, 0, 6]
    x = X[:, :2] / X[:, 2:] + rng.normal(0, 0.5 / F, (n, 2))
    inl = np.zeros(n, dtype=bool)
    inl[rng.permutation(n)[: int(w * n)]] = True
    x[~inl] = rng.uniform(-0.35, 0.35, ((~inl).sum(), 2))
    return x, X, inl


def test_growth_schedule_is_chum_and_matas_recurrence():
    N, m, T_N = 60, 4, 200000
    got = growth_schedule(N, m, T_N)
    # The paper's recurrence, written out: T_n = T_N C(n, m) / C(N, m); T'_{n+1} = T'_n + ceil(T_{n+1} - T_n).
    T = [T_N * math.comb(n, m) / math.comb(N, m) for n in range(m, N + 1)]
    ref = [1]
    for a, b in zip(T[:-1], T[1:]):
        ref.append(ref[-1] + max(1, math.ceil(b - a)))
    assert got.tolist() == ref
    assert (np.diff(got) >= 1).all() and got[0] == 1


def test_non_randomness_is_the_binomial_tail():
    from scipy.stats import binom

    N, m, beta, psi = 40, 4, 0.05, 0.05
    table = min_inliers_table(N, m, beta, psi)
    assert np.isinf(table[: m + 1]).all()
    for n in range(m + 1, N + 1):
        # smallest j with P(Binomial(n - m, beta) >= j - m) < psi
        j = next(j for j in range(m, n + 2) if binom.sf(j - m - 1, n - m, beta) < psi)
        assert table[n] == j, n


def test_samples_follow_the_growth_and_hold_distinct_indices():
    rng = np.random.default_rng(0)
    st = ProsacState.start(200, 4)
    n_t, include = st.sizes(np.arange(1, 65))
    s = st.draw(rng, 0, 64)
    assert s.shape == (64, 4)
    assert (np.sort(s, axis=1)[:, 1:] != np.sort(s, axis=1)[:, :-1]).all()
    assert (s.max(axis=1) < n_t).all() and st.n_cur == n_t[-1]
    assert sorted(s[0].tolist()) == [0, 1, 2, 3]  # the top m come first
    assert (s[include].max(axis=1) == n_t[include] - 1).all()  # the newest correspondence is in its sample


def test_quality_order_is_descending_with_random_ties():
    rng = np.random.default_rng(0)
    q = np.array([0.1, 0.9, np.nan, 0.9, 0.5])
    o = quality_order(q, 5, rng)
    assert set(o[:2].tolist()) == {1, 3} and o[2] == 4 and o[3] == 0 and o[4] == 2
    assert quality_order(None, 3, rng).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="qualities"):
        quality_order(np.ones(2), 3, rng)


def _run(x, X, quality, sampler="prosac", seed=0):
    return epnp_ransac(x, X, RansacConfig(sampler=sampler), F, seed=seed, quality=quality)


def test_an_order_that_marks_the_inliers_cuts_iterations():
    x, X, inl = problem()
    uniform = [_run(x, X, None, "uniform", s) for s in range(3)]
    marked = [_run(x, X, inl.astype(float), seed=s) for s in range(3)]
    random = [_run(x, X, np.random.default_rng(s + 7).random(len(x)), seed=s) for s in range(3)]
    it_u = np.mean([r.iterations for r in uniform])
    it_m = np.mean([r.iterations for r in marked])
    it_r = np.mean([r.iterations for r in random])
    assert it_u > 500  # 25 % inliers, s = 4, p = 0.99: ~1177 by the adaptive rule
    # The order pays: inliers first. Not below ~100: the subset rule may stop only on termination
    # lengths n* >= 100 that the sampler has reached, one new correspondence per iteration at best.
    assert it_m < 0.25 * it_u
    assert it_r > 0.5 * it_u  # an order that knows nothing does not (fails if the order were ignored
    assert it_m < 0.25 * it_r  # ... or if every order were read the same way)
    for r in marked + uniform:
        # The inlier mask is over the correspondences as given (not the sorted order).
        assert r.success and (r.inlier_mask & inl).sum() >= 0.95 * inl.sum() and (r.inlier_mask & ~inl).sum() < 5
        assert r.n_inliers >= 0.95 * inl.sum()


def far_first(seed: int = 0, shift: float = 2.0):
    """A scene whose best-ranked correspondences are ambiguous: 45 distant points (250-400 m: a 2 m
    shift moves them < 4 px) and 15 near matches that agree with a camera ``shift`` m to the side
    rank first, 40 true near inliers next, then 360 true inliers and 140 outliers in random order.
    The shifted pose explains the top 60 only; the true one (the identity) the top 100 but 15 and 445
    of all 600. Static distant structure ranked first by S(t) is the demo store's case."""
    rng = np.random.default_rng(seed)

    def near(k: int) -> np.ndarray:
        return rng.uniform(-2, 2, (k, 3)) + [0, 0, 6]

    z = rng.uniform(250, 400, 45)
    far = np.c_[rng.uniform(-0.3, 0.3, (45, 2)) * z[:, None], z]
    wrong, true, out = near(15), near(400), near(140)
    X = np.vstack([far, wrong, true, out])
    x = np.vstack([far[:, :2] / far[:, 2:], (wrong[:, :2] + [shift, 0]) / wrong[:, 2:], true[:, :2] / true[:, 2:],
                   rng.uniform(-0.35, 0.35, (140, 2))]) + rng.normal(0, 0.5 / F, (600, 2))
    quality = np.r_[np.full(60, 3.0), np.full(40, 2.0), rng.random(500)]
    return x, X, quality


def test_prosac_reaches_ransacs_pose_when_the_top_of_the_order_misleads():
    # The defect this guards: PROSAC took a termination length n* = 100 after ~34 samples drawn from
    # the top 37 only, so k_{n*} counted samples none of which could hold a correspondence ranked
    # 38..100, and it stopped 2 m off with 60 inliers where RANSAC finds 445.
    for seed in range(3):
        x, X, quality = far_first(seed)
        uniform = _run(x, X, None, "uniform", seed)
        prosac = _run(x, X, quality, seed=seed)
        for r in (uniform, prosac):
            centre = -r.cam_from_world[:, :3].T @ r.cam_from_world[:, 3]
            assert r.success and np.linalg.norm(centre) < 0.05, (seed, r.extra, centre)
        assert abs(prosac.n_inliers - uniform.n_inliers) <= 3 and uniform.n_inliers > 400
        assert prosac.extra["n_star"] <= prosac.extra["n_grown"] or prosac.extra["n_star"] == len(X)


def test_an_adverse_order_costs():
    x, X, inl = problem()
    adverse = _run(x, X, (~inl).astype(float))
    marked = _run(x, X, inl.astype(float))
    assert adverse.iterations > 10 * marked.iterations


def test_uniform_ignores_the_quality_and_prosac_is_seeded():
    x, X, inl = problem(seed=3)
    a = _run(x, X, None, "uniform", 5)
    b = _run(x, X, inl.astype(float), "uniform", 5)
    assert a.iterations == b.iterations and np.array_equal(a.inlier_mask, b.inlier_mask)
    c, d = _run(x, X, inl.astype(float), seed=5), _run(x, X, inl.astype(float), seed=5)
    assert c.iterations == d.iterations and np.array_equal(c.inlier_mask, d.inlier_mask)
    assert c.extra["sampler"] == "prosac" and c.extra["n_star"] >= 100


def test_prosac_config_errors():
    with pytest.raises(RansacConfigError, match="sampler"):
        RansacConfig(sampler="napsac")
    with pytest.raises(RansacConfigError, match="prosac_beta"):
        RansacConfig(prosac_beta=0.0)
    x, X, _ = problem()
    with pytest.raises(RansacConfigError, match="only the estimator 'ours'"):
        estimate_pose(x * F + 320, X, np.array([[F, 0, 320], [0, F, 320], [0, 0, 1.0]]), None,
                      RansacConfig(sampler="prosac"), "opencv")


def test_stop_all_keeps_the_order_but_not_the_subset_rule():
    x, X, inl = problem()
    subset = _run(x, X, inl.astype(float))
    full = epnp_ransac(x, X, RansacConfig(sampler="prosac", prosac_stop="all"), F, seed=0, quality=inl.astype(float))
    uniform = _run(x, X, None, "uniform")
    # The order still finds the pose at once, but the loop runs to RANSAC's bound on all 300.
    assert full.last_improvement <= 20 and full.iterations > 3 * subset.iterations
    assert abs(full.iterations - uniform.iterations) < 0.2 * uniform.iterations
    with pytest.raises(RansacConfigError, match="prosac_stop"):
        RansacConfig(prosac_stop="never")
