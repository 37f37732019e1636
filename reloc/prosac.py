"""PROSAC (Chum & Matas, CVPR 2005): samples drawn in order of a per-correspondence quality.

Used by :func:`reloc.ransac.epnp_ransac` with ``RansacConfig(sampler="prosac")``. The
correspondences are sorted best first (:func:`quality_order`; ties in random order from the
query's seed, so a quality with many equal values -- a visibility count -- is not read in
keypoint order); then

* **growth function** (the paper's eq. 3-5): with ``T_n = T_N * C(n, m) / C(N, m)`` the expected
  number of the ``T_N`` uniform samples drawn from the top ``n`` only, ``T'_m = 1`` and
  ``T'_{n+1} = T'_n + ceil(T_{n+1} - T_n)``, the ``t``-th sample is drawn from the top
  ``n(t) = min(n*, smallest n with T'_n >= t)`` correspondences; while ``t <= T'_{n(t)}`` it is the
  ``n(t)``-th correspondence plus ``m - 1`` drawn from the ``n(t) - 1`` above it, after that (the
  growth stopped at ``n*``) ``m`` drawn from the top ``n(t)``. ``T_N = 200000`` as in the paper:
  PROSAC draws like RANSAC from all ``N`` only after ``T_N`` samples, far beyond the iteration cap,
  so an uninformative order costs nothing (its top ``n`` has the inlier ratio of the whole set)
  and an adverse one costs.
* **stopping rule** (the paper's section 2.2, non-randomness + maximality): after each new best
  hypothesis (after local optimization), with ``I_n`` its inliers among the top ``n``:
  non-random when ``I_n >= I_min(n)``, the smallest ``j`` with
  ``P(Binomial(n - m, beta) >= j - m) < psi`` (``beta``: the chance that a wrong pose still
  reprojects a correspondence inside the threshold, ``psi = 0.05``), computed exactly from the
  binomial; maximal once ``k_n = log(eta) / log(1 - (I_n / n)**m)`` samples were drawn, with
  ``eta = 1 - confidence`` (the paper used ``eta = 0.05``; ``1 - confidence`` keeps the same
  confidence as the uniform sampler's adaptive rule, 0.99). ``n*`` is the non-random ``n``
  with the smallest ``k_n`` (ties: the largest ``n``) among ``n >= min(N / 2, 100)``; the loop
  stops after ``clip(k_{n*}, min_iterations, max_iterations)`` iterations and the sampler stops
  growing past ``n*``. With ``n* = N`` this is the uniform sampler's rule on all
  correspondences, so PROSAC never needs more iterations than that rule would on the same best
  hypothesis; a ``n*`` below ``N`` is where the order pays.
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
    """The sampler's growth (``n_cur``, capped at ``n_star``) and the stopping count."""

    N: int
    m: int
    schedule: np.ndarray  # T'_n, n = m..N
    imin: np.ndarray  # I_min(n), n = 0..N
    n_cur: int
    n_star: int
    min_n: int  # the smallest termination length n* may take
    k_star: float = math.inf  # iterations the stopping rule asks for (inf: no non-random solution yet)

    @classmethod
    def start(cls, N: int, m: int, beta: float = PROSAC_BETA, psi: float = PROSAC_PSI,
              T_N: int = PROSAC_T_N, min_n: int = PROSAC_MIN_N) -> ProsacState:
        return cls(N, m, growth_schedule(N, m, T_N), min_inliers_table(N, m, beta, psi), m, N,
                   max(m + 1, min(N // 2, int(min_n))))

    def sizes(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per 1-based iteration ``t``: the subset size n(t) and whether the n(t)-th is in the sample."""
        grow = self.m + np.searchsorted(self.schedule, t, side="left")  # smallest n with T'_n >= t
        cap = max(self.n_cur, self.n_star)
        n_t = np.clip(grow, self.n_cur, cap).astype(np.int64)
        include = self.schedule[np.minimum(n_t - self.m, len(self.schedule) - 1)] >= t
        return n_t, include

    def draw(self, rng: np.random.Generator, t0: int, B: int) -> np.ndarray:
        """B samples (rows of ``m`` distinct indices into the sorted order) for iterations
        t0 + 1 .. t0 + B; advances the growth."""
        t = np.arange(t0 + 1, t0 + B + 1)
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

    def update(self, inliers_sorted: np.ndarray, confidence: float) -> float:
        """Maximality + non-randomness for a new best hypothesis (its inlier mask over the sorted
        correspondences): sets ``n_star`` and returns ``k_{n*}`` (inf: no non-random subset)."""
        N, m = self.N, self.m
        I = np.cumsum(np.asarray(inliers_sorted, dtype=np.int64))  # I[n - 1]: inliers among the top n
        n = np.arange(1, N + 1)
        ok = (n >= self.min_n) & (I >= self.imin[1:])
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
