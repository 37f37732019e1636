"""EPnP RANSAC that reports its iteration count, plus the pycolmap / OpenCV estimators for comparison.

Why our own loop: no library exposes how many hypotheses its EPnP RANSAC drew, and the number of
iterations is what survival pruning is supposed to cut.

- Minimal sample ``s = 4`` by default (EPnP's minimum): the number of trials grows as ``1/w**s``, and at
  30 % inliers s = 5 needs 3.3x the trials of s = 4. Noisier 4-point hypotheses are compensated by
  local optimization (LM on the inliers of each new best hypothesis) and the final refinement.
- Hypotheses are solved with ``cv2.solvePnP(..., SOLVEPNP_EPNP)`` on normalized (undistorted, K = I)
  coordinates computed once; they are generated and scored in small batches (one matmul per batch)
  but *consumed in order*, so the stopping rule and the reported iteration count are exactly those of
  the sequential algorithm: stop after iteration k when k >= clip(N(w), min, max), with
  N(w) = ceil(log(1 - p) / log(1 - w**s)) and w the best inlier ratio so far.
- Degenerate samples are rejected cheaply and still count as iterations: repeated indices are
  re-drawn, samples reusing one 3D point are skipped, and hypotheses that put a sample point behind
  the camera (cheirality) are discarded before scoring.
- The final pose is refined from the best hypothesis (``cv2.solvePnPRefineLM`` or GTSAM with a Huber
  loss), then the inliers are re-scored. A refinement round is kept only if its pose has at least as
  many inliers as the pose it started from; otherwise the earlier pose stays (so the returned pose
  never has fewer inliers than the RANSAC winner: a refinement that trades inliers for a lower
  least-squares cost on the old set has diverged from what RANSAC found).
- Everything runs on the 3D points minus their centroid (the pose is moved back at the end): the
  batched scorer works in float32, which on georeferenced coordinates (~1e6 m) resolves only
  ~6 cm and would miscount inliers; centred, its error is far below the threshold.
- ``sampler = "prosac"``: samples drawn in order of a per-correspondence quality (``quality``, e.g.
  the survival S(t) of each match's point, or ExMaps' visibility score), with PROSAC's growth
  function and its non-randomness + maximality stopping rule at the same confidence
  (:mod:`reloc.prosac`, which states both). ``"uniform"`` (the default) draws as before, and its
  random stream is untouched by the option.
- Iteration floor ``min_iterations = 5``: the adaptive rule alone decides unless w > 0.88 (s = 4,
  p = 0.99), so the reported count shows the differences pruning makes (a floor of 50 held 57 of the
  80 demo queries at exactly 50; this floor holds 6 of them).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from presist.persistence.config import DictConfig
from .prosac import PROSAC_BETA, PROSAC_MIN_N, ProsacState, quality_order
from .refine import refine_gtsam, refine_lm, rodrigues_batch, rotation_to_rvec

ESTIMATORS = ("ours", "pycolmap", "opencv")
REFINERS = ("lm", "gtsam", "none")
SAMPLERS = ("uniform", "prosac")
PROSAC_STOPS = ("subset", "all")


class RansacConfigError(ValueError):
    pass


@dataclass
class RansacConfig(DictConfig):
    _error = RansacConfigError
    _what = "RANSAC option"

    sample_size: int = 4  # EPnP needs >= 4 points; 4 vs 5 measured in docs/benchmarks.md (scripts/bench_ransac.py)
    max_error_px: float = 8.0  # inlier threshold on the reprojection error (OpenCV's default)
    confidence: float = 0.99
    # A small floor: at p = 0.99, s = 4 the adaptive bound N(w) is below 5 only for w > 0.88, so
    # the count reflects the inlier ratio instead of sitting at the floor.
    min_iterations: int = 5
    max_iterations: int = 10000
    batch_size: int = 32  # hypotheses solved and scored together (does not change the result semantics)
    local_optimization: bool = True
    lo_max_points: int = 200  # LM in LO runs on at most this many inliers (speed)
    pretest_points: int = 128  # score on a random subset first; 0 disables (see epnp_ransac)
    refine: str = "lm"  # lm | gtsam | none
    refine_rounds: int = 3  # refine -> re-score rounds until the inlier set stops changing
    huber_px: float = 2.0  # GTSAM Huber threshold
    min_inliers: int = 12  # success needs at least this many inliers
    seed: int = 0
    # uniform: RANSAC's samples; prosac: drawn in order of a per-correspondence quality (reloc.prosac)
    sampler: str = "uniform"
    prosac_beta: float = PROSAC_BETA  # PROSAC's non-randomness: P(an outlier fits a wrong pose)
    prosac_min_n: int = PROSAC_MIN_N  # PROSAC's termination length n* >= min(n / 2, this)
    # subset: PROSAC's own stopping rule (non-randomness + maximality on the top n*, reloc.prosac);
    # all: the uniform sampler's adaptive rule on all correspondences (the order only decides
    # which samples come first: no stop on a pose that explains the top n* and little else)
    prosac_stop: str = "subset"

    def __post_init__(self) -> None:
        if self.sample_size < 4:
            raise RansacConfigError(f"sample_size: EPnP needs at least 4 points, got {self.sample_size}")
        if not 0.0 < self.confidence < 1.0:
            raise RansacConfigError(f"confidence: must be in (0, 1), got {self.confidence}")
        if self.min_iterations < 1 or self.max_iterations < self.min_iterations:
            raise RansacConfigError(
                f"min_iterations/max_iterations: need 1 <= min <= max, got {self.min_iterations}, {self.max_iterations}"
            )
        if self.max_error_px <= 0:
            raise RansacConfigError(f"max_error_px: must be > 0, got {self.max_error_px}")
        if self.refine not in REFINERS:
            raise RansacConfigError(f"refine: expected one of {REFINERS}, got {self.refine!r}")
        if self.batch_size < 1:
            raise RansacConfigError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.sampler not in SAMPLERS:
            raise RansacConfigError(f"sampler: expected one of {SAMPLERS}, got {self.sampler!r}")
        if not 0.0 < self.prosac_beta < 1.0:
            raise RansacConfigError(f"prosac_beta: a probability in (0, 1), got {self.prosac_beta}")
        if self.prosac_stop not in PROSAC_STOPS:
            raise RansacConfigError(f"prosac_stop: expected one of {PROSAC_STOPS}, got {self.prosac_stop!r}")
        if int(self.prosac_min_n) < 1:
            raise RansacConfigError(f"prosac_min_n: a number of correspondences >= 1, got {self.prosac_min_n}")


@dataclass
class PoseResult:
    success: bool
    cam_from_world: np.ndarray | None  # 3x4, world (map) -> camera, OpenCV axes
    inlier_mask: np.ndarray  # (n,) bool over the given correspondences
    n_correspondences: int
    iterations: int | None  # None for estimators that do not expose it
    estimator: str = "ours"
    ransac_inliers: int = 0  # inliers of the best hypothesis (after LO), the w used for stopping
    last_improvement: int = 0  # 1-based iteration of the last new best hypothesis
    time_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_inliers(self) -> int:
        return int(self.inlier_mask.sum())

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_correspondences if self.n_correspondences else 0.0


def num_trials(n_inliers: int, n: int, sample_size: int, confidence: float) -> float:
    """Adaptive RANSAC bound N = log(1 - p) / log(1 - w**s) (inf when no inlier is known)."""
    if n <= 0 or n_inliers <= 0:
        return math.inf
    w = min(n_inliers / n, 1.0)
    ws = w**sample_size
    if ws >= 1.0:
        return 1.0
    denom = math.log1p(-ws)
    if denom == 0.0:
        return math.inf
    return math.ceil(math.log(1.0 - confidence) / denom)


def stop_after(n_inliers: int, n: int, conf: RansacConfig) -> int:
    """Iterations after which the loop stops given the best inlier count so far."""
    nt = num_trials(n_inliers, n, conf.sample_size, conf.confidence)
    return int(min(max(nt, conf.min_iterations), conf.max_iterations))


def normalize_points(points2d_px: np.ndarray, K: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """OpenCV pixel coordinates -> undistorted normalized coordinates (n, 2)."""
    import cv2

    pts = np.ascontiguousarray(points2d_px, dtype=np.float64).reshape(-1, 1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    if dist is None or not np.any(np.asarray(dist)):
        Kinv = np.linalg.inv(K)
        p = pts.reshape(-1, 2)
        return p @ Kinv[:2, :2].T + Kinv[:2, 2]
    # The default 5 fixed-point iterations leave ~1e-5 (a pixel's 1/100) at strong distortion.
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    dist = np.asarray(dist, dtype=np.float64)
    return cv2.undistortPoints(pts, K, dist, None, None, None, criteria).reshape(-1, 2)


def focal_of(K: np.ndarray) -> float:
    return float(math.sqrt(K[0, 0] * K[1, 1]))


class _Scorer:
    """Counts inliers of many hypotheses at once: one (3B x 3) @ (3 x n) product per batch."""

    def __init__(self, xn: np.ndarray, X: np.ndarray, thr: float):
        # float32 halves memory traffic; errors are compared to thr ~1e-2 in normalized units.
        self.Xt = np.ascontiguousarray(X.T, dtype=np.float32)
        self.x0 = np.ascontiguousarray(xn[:, 0], dtype=np.float32)
        self.x1 = np.ascontiguousarray(xn[:, 1], dtype=np.float32)
        self.thr2 = np.float32(thr * thr)
        self.Xd = np.asarray(X, dtype=np.float64)
        self.xd = np.asarray(xn, dtype=np.float64)
        self.thr2d = thr * thr

    def counts(self, Rs: np.ndarray, ts: np.ndarray) -> np.ndarray:
        B = len(Rs)
        P = (Rs.astype(np.float32).reshape(3 * B, 3) @ self.Xt).reshape(B, 3, -1)
        P += ts.astype(np.float32)[:, :, None]
        z = P[:, 2]
        # |x_proj - x|^2 < thr^2  <=>  |P_xy - x z|^2 < thr^2 z^2 for z > 0 (no division)
        e0 = P[:, 0] - self.x0 * z
        e1 = P[:, 1] - self.x1 * z
        ok = (e0 * e0 + e1 * e1 < self.thr2 * (z * z)) & (z > 0)
        return np.count_nonzero(ok, axis=1)

    def mask(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        P = self.Xd @ R.T + t
        z = P[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = ((P[:, :2] / z[:, None] - self.xd) ** 2).sum(1)
        return (z > 0) & (e < self.thr2d)


def _sample(rng: np.random.Generator, n: int, B: int, s: int) -> np.ndarray:
    """B samples of s distinct indices in [0, n); rows with repeats are re-drawn."""
    idx = rng.integers(0, n, size=(B, s))
    while True:
        srt = np.sort(idx, axis=1)
        bad = np.flatnonzero((srt[:, 1:] == srt[:, :-1]).any(axis=1))
        if bad.size == 0:
            return idx
        idx[bad] = rng.integers(0, n, size=(bad.size, s))


def _solve_batch(Xs: np.ndarray, xs: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import cv2

    B = len(Xs)
    rvecs = np.zeros((B, 3))
    tvecs = np.zeros((B, 3))
    ok = valid.copy()
    I3 = np.eye(3)
    epnp = cv2.SOLVEPNP_EPNP
    solve = cv2.solvePnP
    for b in np.flatnonzero(valid):
        try:
            good, rv, tv = solve(Xs[b], xs[b], I3, None, flags=epnp)
        except cv2.error:
            good = False
        if not good:
            ok[b] = False
            continue
        rvecs[b] = rv[:, 0]
        tvecs[b] = tv[:, 0]
    ok &= np.isfinite(rvecs).all(1) & np.isfinite(tvecs).all(1)
    return rvecs, tvecs, ok


def _refine(
    conf: RansacConfig, X: np.ndarray, xn: np.ndarray, R: np.ndarray, t: np.ndarray, focal: float
) -> tuple[np.ndarray, np.ndarray]:
    if conf.refine == "gtsam":
        return refine_gtsam(X, xn, R, t, focal, huber_px=conf.huber_px)
    if conf.refine == "lm":
        return refine_lm(X, xn, R, t)
    return R, t


def epnp_ransac(
    xn: np.ndarray,
    X: np.ndarray,
    conf: RansacConfig | dict[str, Any] | None = None,
    focal_px: float = 1.0,
    seed: int | None = None,
    quality: np.ndarray | None = None,
) -> PoseResult:
    """EPnP RANSAC on normalized 2D points ``xn`` (n, 2) and 3D points ``X`` (n, 3).

    ``focal_px`` converts ``conf.max_error_px`` to normalized units (thr = max_error_px / f). Never
    raises on bad data: too few points or no consistent hypothesis give ``success=False``.
    ``quality`` (n,): with ``conf.sampler == "prosac"``, higher is sampled first (None: the given
    order is best first); the uniform sampler ignores it.
    """
    conf = RansacConfig.from_dict(conf)
    t_start = time.perf_counter()
    xn = np.asarray(xn, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    if len(xn) != len(X):
        raise ValueError(f"epnp_ransac: {len(xn)} 2D points but {len(X)} 3D points")
    n = len(X)
    s = conf.sample_size
    empty = np.zeros(n, dtype=bool)
    if n < max(s, 1):
        return PoseResult(False, None, empty, n, 0, time_s=time.perf_counter() - t_start,
                          extra={"reason": f"{n} correspondences < sample size {s}"})
    thr = conf.max_error_px / focal_px
    rng = np.random.default_rng(conf.seed if seed is None else seed)
    prosac: ProsacState | None = None
    order: np.ndarray | None = None
    if conf.sampler == "prosac":
        # Work on the correspondences sorted best first; the inlier mask is put back at the end.
        order = quality_order(quality, n, rng)
        xn, X = xn[order], X[order]
        # T_N = the iteration cap (the paper: 200000): by the cap every correspondence has been in
        # the sampled subset, so no order can hide the inliers RANSAC would find within its cap.
        prosac = ProsacState.start(n, s, conf.prosac_beta, min_n=conf.prosac_min_n, T_N=conf.max_iterations)
    # Centred 3D points (see the module docstring); the pose is moved back before returning.
    centre = X.mean(axis=0)
    X = X - centre
    scorer = _Scorer(xn, X, thr)
    # Pre-test: a hypothesis is scored on all n points only if its inlier count on a fixed random
    # subset of m points is within 3 sigma of what a hypothesis as good as the current best would
    # get there. Bad hypotheses (most of them) then cost m instead of n point projections; a
    # hypothesis better than the best is dropped with probability ~1e-3, which at worst costs a few
    # extra iterations. Every drawn hypothesis still counts as an iteration.
    m_pre = min(conf.pretest_points, n)
    pre: _Scorer | None = None
    if 0 < m_pre < n:
        sub = rng.permutation(n)[:m_pre]
        pre = _Scorer(xn[sub], X[sub], thr)
    pairs = [(a, b) for a in range(s) for b in range(a + 1, s)]

    best_count = 0
    best_R: np.ndarray | None = None
    best_t: np.ndarray | None = None
    best_sorted: np.ndarray | None = None  # PROSAC: the best's inlier mask, re-read as the subset grows
    grown_at_update = 0
    last_improvement = 0
    stop_at = conf.max_iterations
    k0 = 0  # iterations consumed before the current batch
    iterations = 0
    n_lo = 0

    def local_opt(R: np.ndarray, t: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, int]:
        nonlocal n_lo
        for _ in range(2):
            m = scorer.mask(R, t)
            idx = np.flatnonzero(m)
            if idx.size < 6:
                break
            if idx.size > conf.lo_max_points:
                idx = rng.choice(idx, conf.lo_max_points, replace=False)
            R2, t2 = refine_lm(X[idx], xn[idx], R, t, max_iterations=10)
            c2 = int(scorer.mask(R2, t2).sum())
            n_lo += 1
            if c2 <= count:
                break
            R, t, count = R2, t2, c2
        return R, t, count

    while iterations == 0:
        B = max(1, min(conf.batch_size, stop_at - k0))
        idx = prosac.draw(rng, k0, B) if prosac is not None else _sample(rng, n, B, s)
        Xs = X[idx]  # (B, s, 3)
        xs = xn[idx]
        valid = np.ones(B, dtype=bool)
        for a, b in pairs:  # two correspondences of one 3D point: degenerate
            valid &= ~np.all(Xs[:, a] == Xs[:, b], axis=1)
        rvecs, tvecs, ok = _solve_batch(Xs, xs, valid)
        Rs = rodrigues_batch(rvecs)
        # Cheirality of the sample itself: every sample point in front of the camera.
        depth = np.einsum("bj,bsj->bs", Rs[:, 2, :], Xs) + tvecs[:, 2:3]
        ok &= (depth > 0).all(axis=1)
        counts = np.full(B, -1, dtype=np.int64)
        if pre is not None and best_count > 0 and ok.any():
            w = best_count / n
            bound = m_pre * w - 3.0 * math.sqrt(m_pre * w * (1.0 - w))
            if bound > 0:
                sel = np.flatnonzero(ok)
                ok[sel[pre.counts(Rs[sel], tvecs[sel]) < bound]] = False
        if ok.any():
            counts[ok] = scorer.counts(Rs[ok], tvecs[ok])
        # Walk the batch in order, as the sequential loop would.
        i0 = 0
        consumed = B
        while True:
            cand = np.flatnonzero(counts[i0:] > best_count)
            nxt = i0 + int(cand[0]) if cand.size else B
            i_stop = max(stop_at - 1 - k0, i0)
            if i_stop < nxt:
                iterations = k0 + i_stop + 1
                break
            if nxt >= B:
                break
            R, t, c = Rs[nxt], tvecs[nxt], int(counts[nxt])
            if conf.local_optimization and c >= s + 2:
                R, t, c = local_opt(R, t, c)
            best_R, best_t, best_count = R, t, c
            last_improvement = k0 + nxt + 1
            if prosac is None or conf.prosac_stop == "all":
                stop_at = stop_after(best_count, n, conf)
            else:
                best_sorted = scorer.mask(R, t)
                grown_at_update = prosac.n_cur
                k_star = prosac.update(best_sorted, conf.confidence)
                stop_at = conf.max_iterations if not math.isfinite(k_star) else \
                    int(min(max(k_star, conf.min_iterations), conf.max_iterations))
            if k0 + nxt + 1 >= stop_at:
                iterations = k0 + nxt + 1
                break
            i0 = nxt + 1
            if prosac is not None and conf.prosac_stop == "subset":
                # The rest of the batch was drawn before n* changed: draw it again from here.
                consumed = i0
                prosac.keep(consumed)
                break
        if iterations == 0:
            k0 += consumed
            if k0 >= conf.max_iterations:
                iterations = k0
            elif best_sorted is not None and prosac is not None and prosac.n_cur > grown_at_update:
                # The subset grew past where the best was last judged: longer termination lengths
                # are now sampled and may end the loop on the same hypothesis.
                grown_at_update = prosac.n_cur
                k_star = prosac.update(best_sorted, conf.confidence)
                if math.isfinite(k_star):
                    stop_at = int(min(max(k_star, conf.min_iterations), conf.max_iterations))
                    if k0 >= stop_at:
                        iterations = k0

    if best_R is None:
        return PoseResult(False, None, empty, n, iterations, time_s=time.perf_counter() - t_start,
                          extra={"reason": "no valid hypothesis"})
    R, t = best_R, best_t
    mask = scorer.mask(R, t)
    if conf.refine != "none" and mask.sum() >= 6:
        for _ in range(conf.refine_rounds):
            R2, t2 = _refine(conf, X[mask], xn[mask], R, t, focal_px)
            m2 = scorer.mask(R2, t2)
            # Keep the refined pose only if it lost no inliers (the module docstring's rule).
            if m2.sum() < mask.sum():
                break
            changed = not np.array_equal(m2, mask)
            R, t, mask = R2, t2, m2
            if not changed:
                break
    n_in = int(mask.sum())
    # Back from centred coordinates: R (X - c) + t = R X + (t - R c).
    pose = np.hstack([R, (t.reshape(3) - R @ centre).reshape(3, 1)])
    extra: dict[str, Any] = {"local_optimizations": n_lo}
    if prosac is not None and order is not None:
        back = np.empty(n, dtype=bool)
        back[order] = mask
        mask = back
        extra.update(sampler="prosac", n_star=prosac.n_star, n_grown=prosac.n_cur)
    return PoseResult(
        success=n_in >= conf.min_inliers,
        cam_from_world=pose,
        inlier_mask=mask,
        n_correspondences=n,
        iterations=iterations,
        estimator="ours",
        ransac_inliers=best_count,
        last_improvement=last_improvement,
        time_s=time.perf_counter() - t_start,
        extra=extra,
    )


# ----------------------------------------------------------------------------- other estimators


def _pycolmap_camera(K: np.ndarray, dist: np.ndarray | None, width: int, height: int):
    import pycolmap

    d = np.zeros(8) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if not np.any(d):
        return pycolmap.Camera(model="PINHOLE", width=width, height=height,
                               params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
    d = np.concatenate([d, np.zeros(max(0, 8 - len(d)))])
    if np.any(d[4:]):
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]]
        return pycolmap.Camera(model="FULL_OPENCV", width=width, height=height, params=params)
    return pycolmap.Camera(model="OPENCV", width=width, height=height,
                           params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, d[0], d[1], d[2], d[3]])


def pycolmap_ransac(
    points2d_px: np.ndarray,
    X: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None,
    conf: RansacConfig | dict[str, Any] | None = None,
    image_size: tuple[int, int] | None = None,
    seed: int | None = None,
) -> PoseResult:
    """COLMAP's LO-RANSAC (P3P) + Ceres refinement; pixel inputs in OpenCV convention."""
    import pycolmap

    conf = RansacConfig.from_dict(conf)
    t0 = time.perf_counter()
    n = len(X)
    w, h = image_size or (int(2 * K[0, 2] + 1), int(2 * K[1, 2] + 1))
    empty = np.zeros(n, dtype=bool)
    if n < 4:
        return PoseResult(False, None, empty, n, None, "pycolmap", time_s=time.perf_counter() - t0)
    cam = _pycolmap_camera(K, dist, w, h)
    opt = pycolmap.AbsolutePoseEstimationOptions()
    opt.ransac.max_error = conf.max_error_px
    opt.ransac.confidence = conf.confidence
    opt.ransac.min_num_trials = conf.min_iterations
    opt.ransac.max_num_trials = conf.max_iterations
    opt.ransac.random_seed = int(conf.seed if seed is None else seed) % (2**31)
    pts2 = np.ascontiguousarray(points2d_px, dtype=np.float64) + 0.5  # COLMAP pixel centres
    res = pycolmap.estimate_and_refine_absolute_pose(pts2, np.ascontiguousarray(X, dtype=np.float64), cam, opt)
    dt = time.perf_counter() - t0
    if res is None:
        return PoseResult(False, None, empty, n, None, "pycolmap", time_s=dt)
    pose = np.asarray(res["cam_from_world"].matrix(), dtype=np.float64)
    mask = np.asarray(res["inlier_mask"], dtype=bool).reshape(n)
    return PoseResult(int(mask.sum()) >= conf.min_inliers, pose, mask, n, None, "pycolmap",
                      ransac_inliers=int(mask.sum()), time_s=dt)


def opencv_ransac(
    xn: np.ndarray,
    X: np.ndarray,
    conf: RansacConfig | dict[str, Any] | None = None,
    focal_px: float = 1.0,
    seed: int | None = None,
) -> PoseResult:
    """``cv2.solvePnPRansac`` with EPnP on normalized coordinates (it does not report iterations)."""
    import cv2

    conf = RansacConfig.from_dict(conf)
    t0 = time.perf_counter()
    n = len(X)
    empty = np.zeros(n, dtype=bool)
    if n < 5:  # OpenCV's EPnP RANSAC draws 5-point samples
        return PoseResult(False, None, empty, n, None, "opencv", time_s=time.perf_counter() - t0)
    cv2.setRNGSeed(int(conf.seed if seed is None else seed) % (2**31))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(X, dtype=np.float64),
        np.ascontiguousarray(xn, dtype=np.float64),
        np.eye(3),
        None,
        iterationsCount=conf.max_iterations,
        reprojectionError=conf.max_error_px / focal_px,
        confidence=conf.confidence,
        flags=cv2.SOLVEPNP_EPNP,
    )
    dt = time.perf_counter() - t0
    if not ok or rvec is None:
        return PoseResult(False, None, empty, n, None, "opencv", time_s=dt)
    R = rodrigues_batch(rvec.reshape(1, 3))[0]
    t = tvec.reshape(3)
    # Report inliers with the same rule as ours (OpenCV's own set is from before its refinement).
    mask = _Scorer(xn, X, conf.max_error_px / focal_px).mask(R, t)
    return PoseResult(int(mask.sum()) >= conf.min_inliers, np.hstack([R, t.reshape(3, 1)]), mask, n, None,
                      "opencv", ransac_inliers=0 if inl is None else len(inl), time_s=dt)


def estimate_pose(
    points2d_px: np.ndarray,
    X: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray | None = None,
    conf: RansacConfig | dict[str, Any] | None = None,
    estimator: str = "ours",
    image_size: tuple[int, int] | None = None,
    seed: int | None = None,
    quality: np.ndarray | None = None,
) -> PoseResult:
    """Absolute pose from OpenCV-pixel 2D points and 3D points with the chosen estimator
    (``quality``: per correspondence, for ``conf.sampler == "prosac"``; only ``ours`` has it)."""
    conf = RansacConfig.from_dict(conf)
    if estimator not in ESTIMATORS:
        raise RansacConfigError(f"estimator: expected one of {ESTIMATORS}, got {estimator!r}")
    if conf.sampler != "uniform" and estimator != "ours":
        raise RansacConfigError(f"sampler {conf.sampler!r}: only the estimator 'ours' has it (got {estimator!r})")
    points2d_px = np.asarray(points2d_px, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
    if estimator == "pycolmap":
        return pycolmap_ransac(points2d_px, X, K, dist, conf, image_size, seed)
    t0 = time.perf_counter()
    xn = normalize_points(points2d_px, K, dist)
    t_norm = time.perf_counter() - t0
    f = focal_of(K)
    res = opencv_ransac(xn, X, conf, f, seed) if estimator == "opencv" else epnp_ransac(xn, X, conf, f, seed, quality)
    res.time_s += t_norm
    return res


__all__ = [
    "ESTIMATORS",
    "PoseResult",
    "RansacConfig",
    "RansacConfigError",
    "SAMPLERS",
    "epnp_ransac",
    "estimate_pose",
    "focal_of",
    "normalize_points",
    "num_trials",
    "opencv_ransac",
    "pycolmap_ransac",
    "rotation_to_rvec",
    "stop_after",
]
