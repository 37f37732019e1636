"""PROSAC (Chum & Matas, CVPR 2005): samples drawn in order of a per-correspondence quality.

Used by :func:`reloc.ransac.epnp_ransac` with ``RansacConfig(sampler="prosac")``. The
correspondences are sorted best first (:func:`quality_order`; ties in random order from the
query's seed, so a quality with many equal values -- a visibility count -- is not read in
keypoint order); then

* **growth function** (the paper's eq. 3-5): with ``T_n = T_N * C(n, m) / C(N, m)`` the expected
  number of the ``T_N`` uniform samples drawn from the top ``n`` only, ``T'_m = 1`` and
  ``T'_{n+1} = T'_n + ceil(T_{n+1} - T_n)``, the ``t``-th sample is drawn from the top
  ``n(t) = min(N, smallest n with T'_n >= t)`` correspondences; while ``t <= T'_{n(t)}`` it is the
  ``n(t)``-th correspondence plus ``m - 1`` drawn from the ``n(t) - 1`` above it, after that (past
  ``T'_N``) ``m`` drawn from all ``N``. ``T_N``: the paper used 200000;
  :func:`reloc.ransac.epnp_ransac` passes its iteration cap (10000 by default), so by the cap every
  correspondence has been in the sampled subset and PROSAC has drawn from all ``N`` like RANSAC: an
  adverse order costs iterations, but cannot hide the inliers RANSAC would find within its cap.
* **stopping rule** (the paper's section 2.2, non-randomness + maximality): after each new best
  hypothesis (after local optimization), and again whenever the sampled subset has grown, with
  ``I_n`` its inliers among the top ``n``: non-random when ``I_n >= I_min(n)``, the smallest ``j``
  with ``P(Binomial(n - m, beta) >= j - m) < psi`` (``beta``: the chance that a wrong pose still
  reprojects a correspondence inside the threshold, ``psi = 0.05``), computed exactly from the
  binomial; maximal once ``k_n = log(eta) / log(1 - (I_n / n)**m)`` samples were drawn, with
  ``eta = 1 - confidence`` (the paper used ``eta = 0.05``; ``1 - confidence`` keeps the same
  confidence as the uniform sampler's adaptive rule, 0.99). The termination length ``n*`` is the
  subset the sampler has reached, ``n_cur``, if it is at least ``min(N / 2, 100)`` and the best is
  non-random there, or ``N`` (the uniform sampler's rule on all correspondences, always a
  candidate, as in OpenCV's USAC), whichever asks for fewer samples; the loop stops after
  ``clip(k_{n*}, min_iterations, max_iterations)`` iterations. So PROSAC never needs more
  iterations than the uniform rule would on the same best hypothesis; ``n* = n_cur < N`` is where
  the order pays. The subset keeps growing until the loop stops.
* **why ``n* = n_cur``** (the paper takes the ``n`` with the smallest ``k_n`` over all ``n``, and
  stops growing past it): ``k_n`` counts samples drawn from the top ``n``; samples drawn from the
  top ``n_cur < n`` never held a correspondence ranked ``n_cur + 1 .. n``, and a pose maximal in a
  prefix shorter than ``n_cur`` says nothing of the better one the sampled subset may hold. The rule
  as first written here (smallest ``k_n`` over ``n >= min(N / 2, 100)``, growth capped there,
  ``T_N = 200000``) on the demo store (S(t) order) stopped after 8 samples from the top 35 with
  ``n* = 100``, on a pose 1.1 m off that explained 82 of the top 100 (the true pose: 85) and no
  other correspondence (the true pose: 569 of 656); another query stopped 3.1 m off on a pose
  maximal in the top 104 (41 vs 33) while the top 150 already favoured the true one (78 vs 43).
* **what it cannot do**: a self-consistent set of wrong matches that fills the top ``n_cur`` when
  the rule first applies (``n_cur = 100``) is, by the order, the best explanation there, and PROSAC
  stops on it; only ``prosac_stop = "all"`` rules that out.
* ``RansacConfig.prosac_stop = "all"`` replaces this rule by the uniform sampler's adaptive rule on
  all ``N`` correspondences: the order then only decides which samples come first, and a pose that
  explains the top ``n*`` and little else cannot end the search.
* **two safeguards from OpenCV's USAC** (``usac/termination.cpp``, ``ransac_solvers.cpp``): the
  minimum termination length ``min(N / 2, 100)`` and ``beta = 0.05``. Without them (the paper's
  rule over every ``n > m``, ``beta = 0.01``), on the demo store PROSAC ordered by S(t) stopped
  after ~5 iterations on poses that fit the top 8-30 correspondences (a cluster on one object)
  and little else: 21 of 80 queries lost inliers, one from 608 to 33.

Everything here is a pure function of its arrays and the generator it is given.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PROSAC_T_N = 200000  # Chum & Matas 2005, section 3: T_N = 200000
PROSAC_PSI = 0.05  # non-randomness: P(a random solution has this support) < psi
PROSAC_BETA = 0.05  # P(an outlier is consistent with a wrong model), as OpenCV's USAC
PROSAC_MIN_N = 100  # n* >= min(N / 2, PROSAC_MIN_N), as OpenCV's USAC (its prosac_termination_length)


def quality_order(quality: np.ndarray | None, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` correspondences best first: ``quality`` descending (NaN last), ties in
    random order; None: the given order (already sorted best first, as OpenCV's PROSAC takes them)."""
    if quality is None:
        return np.arange(n, dtype=np.int64)
    q = np.asarray(quality, dtype=np.float64).reshape(-1)
    if len(q) != n:
        raise ValueError(f"prosac: {len(q)} qualities for {n} correspondences")
    q = np.where(np.isnan(q), -np.inf, q)
    # lexsort: the last key is primary (quality descending), the random key breaks ties.
    return np.lexsort((rng.random(n), -q)).astype(np.int64)


def growth_schedule(N: int, m: int, T_N: int = PROSAC_T_N) -> np.ndarray:
    """``T'_n`` for n = m..N (index n - m), the iteration up to which the n-th correspondence is in
    every sample (eq. 3-5). Strictly increasing by at least 1 per step."""
    if N < m:
        return np.zeros(0, dtype=np.int64)
    n = np.arange(m, N + 1, dtype=np.float64)
    # T_n = T_N * prod_{i<m} (n - i) / (N - i), in logs (C(N, m) overflows nothing this way).
    logT = math.log(T_N) + sum(np.log(n - i) - math.log(N - i) for i in range(m))
    T = np.exp(logT)
    steps = np.ceil(np.diff(T)).clip(min=1.0)
    return np.concatenate([[1], 1 + np.cumsum(steps)]).astype(np.int64)


def min_inliers_table(N: int, m: int, beta: float = PROSAC_BETA, psi: float = PROSAC_PSI) -> np.ndarray:
    """``I_min(n)`` for n = 0..N (non-randomness, exact binomial): the smallest support that a
    wrong model reaches with probability below ``psi``; ``inf`` for n <= m."""
    from scipy.stats import binom

    out = np.full(N + 1, np.inf)
    if N > m:
        n = np.arange(m + 1, N + 1)
        # smallest j with P(X >= j) = sf(j - 1) < psi: binom.ppf(1 - psi) + 1, or one more where the
        # tail equals psi exactly (ppf takes CDF >= 1 - psi).
        j = binom.ppf(1.0 - psi, n - m, beta) + 1.0
        j = np.where(binom.sf(j - 1.0, n - m, beta) < psi, j, j + 1.0)
        out[m + 1:] = m + j
    return out


@dataclass
class ProsacState:
    """The sampler's growth (``n_cur``), the termination length of the last rule (``n_star``: ``n_cur``
    or ``N``) and the stopping count."""

    N: int
    m: int
    schedule: np.ndarray  # T'_n, n = m..N
    imin: np.ndarray  # I_min(n), n = 0..N
    n_cur: int
    n_star: int
    min_n: int  # the smallest termination length n* may take
    k_star: float = math.inf  # iterations the stopping rule asks for (inf: no non-random solution yet)
    _n_before: int = 0  # n_cur and t0 before the last draw (keep() rewinds to them)
    _t0: int = 0

    @classmethod
    def start(cls, N: int, m: int, beta: float = PROSAC_BETA, psi: float = PROSAC_PSI,
              T_N: int = PROSAC_T_N, min_n: int = PROSAC_MIN_N) -> ProsacState:
        return cls(N, m, growth_schedule(N, m, T_N), min_inliers_table(N, m, beta, psi), m, N,
                   max(m + 1, min(N // 2, int(min_n))))

    def sizes(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per 1-based iteration ``t``: the subset size n(t) and whether the n(t)-th is in the sample."""
        grow = self.m + np.searchsorted(self.schedule, t, side="left")  # smallest n with T'_n >= t
        n_t = np.clip(grow, self.n_cur, self.N).astype(np.int64)
        include = self.schedule[np.minimum(n_t - self.m, len(self.schedule) - 1)] >= t
        return n_t, include

    def draw(self, rng: np.random.Generator, t0: int, B: int) -> np.ndarray:
        """B samples (rows of ``m`` distinct indices into the sorted order) for iterations
        t0 + 1 .. t0 + B; advances the growth."""
        t = np.arange(t0 + 1, t0 + B + 1)
        self._n_before, self._t0 = self.n_cur, t0
        n_t, include = self.sizes(t)
        m = self.m
        # m - 1 from the top n - 1 (the n-th is added) or m from the top n.
        pool = np.where(include, n_t - 1, n_t)
        idx = np.empty((B, m), dtype=np.int64)
        idx[:, : m - 1] = (rng.random((B, m - 1)) * pool[:, None]).astype(np.int64)
        last_rand = (rng.random(B) * pool).astype(np.int64)
        idx[:, m - 1] = np.where(include, n_t - 1, last_rand)
        while True:
            srt = np.sort(idx, axis=1)
            bad = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
            if bad.size == 0:
                break
            r = rng.random((bad.size, m))
            redraw = (r * pool[bad, None]).astype(np.int64)
            fixed = include[bad]
            redraw[fixed, m - 1] = n_t[bad][fixed] - 1
            idx[bad] = redraw
        self.n_cur = int(max(self.n_cur, n_t[-1]))
        return idx

    def keep(self, k: int) -> None:
        """Only the first ``k`` samples of the last :meth:`draw` were used (the rest are drawn again):
        the growth goes back to where the ``k``-th sample left it."""
        if k <= 0:
            self.n_cur = self._n_before
            return
        t = np.array([self._t0 + k])
        n_cur, self.n_cur = self.n_cur, self._n_before
        self.n_cur = min(n_cur, int(self.sizes(t)[0][0]))

    def update(self, inliers_sorted: np.ndarray, confidence: float) -> float:
        """Maximality + non-randomness for a new best hypothesis (its inlier mask over the sorted
        correspondences): sets ``n_star`` and returns ``k_{n*}``, ``n*`` the subset the sampler has
        reached (``n_cur``) or ``N``; call it again when ``n_cur`` has grown."""
        N, m = self.N, self.m
        I = np.cumsum(np.asarray(inliers_sorted, dtype=np.int64))  # I[n - 1]: inliers among the top n
        n = np.arange(1, N + 1)
        # The termination length is the subset the sampler has reached (n_cur): every sample so far
        # was drawn from it, none held a correspondence below it, so k_n counts them for n = n_cur
        # and for no longer n; taking the n with the smallest k_n below n_cur instead stops on a
        # pose that is maximal in a short prefix while the sampled subset holds a better one.
        # n = N is the uniform sampler's rule on all correspondences, always a candidate (as in
        # OpenCV's USAC): PROSAC then never runs longer than that rule on the same hypothesis.
        nc = self.n_cur
        ok = (n == N)
        if nc >= self.min_n and I[nc - 1] >= self.imin[nc]:
            ok = ok | (n == nc)
        if not ok.any():
            self.k_star = math.inf
            return self.k_star
        eps = I[ok] / n[ok]
        ws = eps**m
        with np.errstate(divide="ignore"):
            denom = np.log1p(-np.minimum(ws, 1.0))
        k = np.where(ws >= 1.0, 1.0, np.ceil(math.log(1.0 - confidence) / np.where(denom == 0.0, -1e-300, denom)))
        best = np.flatnonzero(k == k.min())[-1]  # ties: the largest n
        self.n_star = int(n[ok][best])
        self.k_star = float(k[best])
        return self.k_star


__all__ = ["PROSAC_BETA", "PROSAC_MIN_N", "PROSAC_PSI", "PROSAC_T_N", "ProsacState", "growth_schedule", "min_inliers_table",
           "quality_order"]
