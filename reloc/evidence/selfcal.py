"""``presist calibrate --self MAPDIR --evidence LOG``: the detection model from the map's own data.

A user's scene has no ground truth, so the rates of the graded detector cannot be counted as
``presist calibrate`` does on a synthetic store. They can be estimated jointly with the points'
states by EM over the evidence log (version 3 records carry each observation's outcome and
(angle, scale) bin):

* the hidden state of a point is its departure time T, with the map's filter as its prior
  (``p_map(t)`` = the map's belief that the point is still there at t, from its prior and its
  map-time sightings; the mass before the first logged look is "gone at every look");
* given the outcome tables L1[b, o] = P(o | present, bin b) and L0[b, o] = P(o | departed, b),
  the posterior of T over the gaps between a point's looks is the persistence filter's
  (E-step, exact, vectorized over all points: prefix sums of log L1, suffix sums of log L0);
  looks of one session are tempered as the log folds them (weight 1 / (1 + (n - 1) rho) for n
  looks in the session, ``fold = "session"``), so the E-step believes the evidence exactly as
  much as the filter does;
* each look's posterior probability of presence gamma weights its outcome into the present
  counts and 1 - gamma into the departed ones (M-step, Laplace-smoothed; a bin with less than
  ``min_count`` effective looks of a class takes that class's shares over all bins).

It starts from the log's own model (the one the looks were scored with) and stops when the mean
log-likelihood per point gains less than ``tol``. What it can learn is limited by what the log
holds: with an uninformative prior (every point predicted present) a departure is found only
when its looks change clearly from present-like to departed-like; L0 of outcomes that departed
points rarely produce stays near its start. ``counts["em"]`` reports the effective present and
departed looks behind each table.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .fold import record_likelihoods
from .log import check_header, header_fold, header_rho, read_log, refuse_baked
from .model import RATE_HI, RATE_LO, DetectionModel, EvidenceError

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap


def _log_observations(pmap: PersistentMap, log: str | os.PathLike) -> tuple[dict[str, Any], DetectionModel]:
    """Flat arrays of every look in LOG: map row, time, outcome, bin, session weight."""
    p = Path(log)
    contents = read_log(p)
    check_header(p, contents.header, pmap)
    refuse_baked(p, pmap)
    header = contents.header or {}
    try:
        model = DetectionModel.from_dict(header.get("detection_model"))
    except EvidenceError as e:
        raise EvidenceError(f"{p}:1: detection_model: {e}") from None
    if model.detector != "graded":
        raise EvidenceError(f"{p}: self-calibration fits the graded detector's outcome tables; this log was recorded "
                            f"with detector {model.detector!r}")
    rows, times, outs, bins, sess = [], [], [], [], []
    for rec in contents.records:
        if not rec["detected"] and not rec["missed"]:
            continue
        if "outcome_detected" not in rec or "bin_detected" not in rec:
            raise EvidenceError(f"{p}:{rec['_line']}: the record has no outcome/bin per observation (a log written "
                                "before version 3); record a new log with presist localize --update")
        ids, *_ = record_likelihoods(rec)
        rows.append(pmap.rows_of(ids))
        times.append(np.full(ids.size, float(rec["time"])))
        outs.append(np.asarray(list(rec["outcome_detected"]) + list(rec["outcome_missed"]), np.int64))
        bins.append(np.asarray(list(rec["bin_detected"]) + list(rec["bin_missed"]), np.int64))
        sess.append(np.full(ids.size, str(rec.get("session")), dtype=object) if rec.get("session") is not None
                    else np.full(ids.size, f"\0{rec['_line']}", dtype=object))
    if not rows:
        raise EvidenceError(f"{p}: no observations to calibrate from (no localized query in the log)")
    obs = {"row": np.concatenate(rows), "t": np.concatenate(times), "out": np.concatenate(outs),
           "bin": np.concatenate(bins), "session": np.concatenate(sess), "fold": header_fold(header),
           "rho": header_rho(header),
           "records": len(contents.records)}
    n_out, n_bin = model.n_outcomes, (len(model.angle_edges) - 1) * (len(model.scale_edges) - 1)
    if obs["out"].max(initial=0) >= n_out or obs["bin"].max(initial=0) >= n_bin:
        raise EvidenceError(f"{p}: outcome/bin indices beyond the header model's {n_out} outcomes x {n_bin} bins")
    return obs, model


def _segments(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, lengths) of runs of equal consecutive keys."""
    start = np.r_[True, key[1:] != key[:-1]]
    starts = np.flatnonzero(start)
    return starts, np.diff(np.r_[starts, key.size])


def e_step(log_s: np.ndarray, seg_start: np.ndarray, seg_len: np.ndarray, la: np.ndarray,
           lb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posterior P(present at look j) per look and log-likelihood per point.

    Looks sorted by (point, time); a point's looks are one segment. ``log_s`` (n_looks,) = log of
    the prior belief that the point is still there at the look; ``la`` / ``lb`` = (tempered) log
    likelihoods of the look's outcome if present / departed. With k the number of looks at which
    the point was still there (k = 0..m), P(k) = S(t_k) - S(t_{k+1}) (S(t_0) := 1, S(t_{m+1}) := 0)
    and the weight of k is P(k) exp(sum_{j<=k} la_j + sum_{j>k} lb_j)."""
    n = la.size
    n_seg = seg_start.size
    seg_of = np.repeat(np.arange(n_seg), seg_len)
    pos = np.arange(n) - np.repeat(seg_start, seg_len)  # 0-based position in the segment
    # Weights live on an array with one extra slot per segment: slot (start + seg + pos + 1) = k = pos + 1,
    # slot (start + seg) = k = 0.
    off = seg_start + np.arange(n_seg)  # slot of k = 0 per segment
    m = n + n_seg
    ca = np.cumsum(la)
    base_a = np.repeat(ca[seg_start] - la[seg_start], seg_len)
    pre_a = ca - base_a  # sum_{j<=pos} la
    cb = np.cumsum(lb)
    seg_end_b = cb[seg_start + seg_len - 1]
    suf_b = np.repeat(seg_end_b, seg_len) - cb  # sum_{j>pos} lb
    tot_b = seg_end_b - (cb[seg_start] - lb[seg_start])  # sum of all lb: k = 0
    # interval masses: S(t_k) - S(t_{k+1}) in log space
    s = np.exp(np.minimum(log_s, 0.0))
    s_next = np.r_[s[1:], 0.0]
    last = pos == seg_len[seg_of] - 1
    s_next[last] = 0.0
    with np.errstate(divide="ignore"):
        lp_k = np.log(np.maximum(s - s_next, 0.0))  # k = pos + 1: there at looks 0..pos, gone by pos + 1
        lp_0 = np.log(np.maximum(1.0 - s[seg_start], 0.0))  # gone before the first look
    lw = np.empty(m)
    lw[off] = lp_0 + tot_b
    lw[off[seg_of] + pos + 1] = lp_k + pre_a + suf_b
    seg_w = np.repeat(np.arange(n_seg), seg_len + 1)
    top = np.full(n_seg, -np.inf)
    np.maximum.at(top, seg_w, lw)
    top = np.where(np.isfinite(top), top, 0.0)
    e = np.exp(lw - top[seg_w])
    z = np.bincount(seg_w, weights=e, minlength=n_seg)
    ll = top + np.log(np.maximum(z, 1e-300))
    # gamma_j = P(k > pos_j) = sum of weights of slots after look j's own k = pos: reverse cumsum in the segment
    rc = np.cumsum(e[::-1])[::-1]  # sum from slot i to the end of the array
    seg_stop = off + seg_len + 1  # one past the segment's last slot
    after = np.r_[rc, 0.0][seg_stop]  # mass of later segments
    slot = off[seg_of] + pos + 1  # slot k = pos + 1
    gamma = (rc[slot] - after[seg_of]) / z[seg_of]
    return np.clip(gamma, 0.0, 1.0), ll


def self_calibrate(pmap: PersistentMap, log: str | os.PathLike, min_count: float = 50.0, max_iter: int = 200,
                   tol: float = 1e-6, fold: str | None = None, prior_strength: float = 0.0,
                   fit_hazard: bool = False) -> DetectionModel:
    """The graded outcome tables fitted by EM to LOG's looks (module doc); the returned model has
    the log's bins, window and support test. ``prior_strength`` > 0: a Dirichlet prior centred on
    the log's own model with that many pseudo-looks per bin and class (MAP-EM), so that outcomes
    the log cannot tell apart keep their starting rates instead of drifting. ``fit_hazard``: the
    E-step's prior is the map's filter with its hazard scaled by one factor beta for all points,
    fitted jointly (a map built with an uninformative prior says everything stays; with beta = 1
    EM would explain only the clearest departures and bias the departed tables)."""
    obs, model = _log_observations(pmap, log)
    fold = fold or obs["fold"]
    order = np.lexsort((obs["t"], obs["row"]))
    row, t, out, b, sess = (obs[k][order] for k in ("row", "t", "out", "bin", "session"))
    seg_start, seg_len = _segments(row)
    # The prior belief per look: the map's filter (prior + map-time sightings) at the look's time,
    # log p = log_ratio - beta x(t), with its hazard x scaled by beta (fitted below, or 1).
    lr0, x = _prior_terms(pmap, row, t)
    weight = np.ones(row.size)
    if fold == "session":  # as the filter folds them: n looks of a session count n / (1 + (n - 1) rho)
        key = np.char.add(np.char.add(row.astype(str), "|"), sess.astype(str))
        _, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        weight = 1.0 / (1.0 + (cnt[inv] - 1) * obs["rho"])
    n_out = model.n_outcomes
    shape = (len(model.angle_edges) - 1, len(model.scale_edges) - 1)
    n_bin = int(np.prod(shape))
    th1 = np.asarray(model.p_outcome["present"], np.float64).reshape(n_out, n_bin)
    th0 = np.asarray(model.p_outcome["departed"], np.float64).reshape(n_out, n_bin)
    start1, start0 = th1.copy(), th0.copy()
    prev = -np.inf
    it = 0
    ll = np.zeros(0)
    beta = 1.0
    for it in range(1, max_iter + 1):
        la = weight * np.log(th1[out, b])
        lb = weight * np.log(th0[out, b])
        if fit_hazard:
            beta = _best_beta(lr0, x, seg_start, seg_len, la, lb, beta)
        gamma, ll = e_step(np.minimum(lr0 - beta * x, 0.0), seg_start, seg_len, la, lb)
        th1 = _m_step(out, b, gamma, n_out, n_bin, min_count, start1, prior_strength)
        th0 = _m_step(out, b, 1.0 - gamma, n_out, n_bin, min_count, start0, prior_strength)
        cur = float(ll.mean())
        if cur - prev < tol:
            break
        prev = cur
    eff1 = np.bincount(b, weights=gamma, minlength=n_bin)
    eff0 = np.bincount(b, weights=1 - gamma, minlength=n_bin)
    d = model.to_dict()
    d.update(p_outcome={"present": np.round(np.clip(th1, RATE_LO, RATE_HI), 4).reshape(n_out, *shape).tolist(),
                        "departed": np.round(np.clip(th0, RATE_LO, RATE_HI), 4).reshape(n_out, *shape).tolist()},
             source=f"self-calibrated (EM over {Path(log).name}: {obs['records']} records, {row.size} looks at "
                    f"{seg_start.size} points, fold {fold}, {it} iterations"
                    + (f", Dirichlet prior of {prior_strength:g} looks per bin and class" if prior_strength > 0 else "")
                    + (f", the prior's hazard x {beta:.3g}" if fit_hazard else "")
                    + f") from: {model.source}",
             counts={"em": {"iterations": it, "log_lik_per_point": float(ll.mean()), "looks": int(row.size),
                            "prior_strength": float(prior_strength), "hazard_scale": float(beta),
                            "points": int(seg_start.size), "effective_present": np.round(eff1.reshape(shape), 1).tolist(),
                            "effective_departed": np.round(eff0.reshape(shape), 1).tolist(),
                            "points_departed": float((1 - gamma[seg_start + seg_len - 1]).sum())}})
    # the binary tables, for reading: the share of looks recorded as misses per class
    miss_o = th1 < th0  # per (outcome, bin): the detector writes a miss where L1 < L0
    d["p_miss"] = np.round(np.clip((th1 * miss_o).sum(0).reshape(shape), RATE_LO, RATE_HI), 4).tolist()
    d["p_false"] = float(np.round(np.clip(float((th0 * ~miss_o).sum(0).mean()), RATE_LO, RATE_HI), 4))
    return DetectionModel.from_dict(d)


def _prior_terms(pmap: PersistentMap, rows: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(log_ratio, x(t)) of the map's filter at each look: its belief is exp(log_ratio - x(t)) at
    t >= its last map-time sighting (``FilterBank``'s state), x = ((t - t0) / lam)^k."""
    bank = pmap.bank
    tt = np.maximum(t, np.asarray(bank.last_time)[rows])
    el = np.maximum(tt - np.asarray(bank.t0)[rows], 0.0)
    x = (el / np.asarray(bank.lam)[rows]) ** np.asarray(bank.k)[rows]
    return np.asarray(bank.log_ratio)[rows].astype(np.float64), x


def _best_beta(lr0: np.ndarray, x: np.ndarray, seg_start: np.ndarray, seg_len: np.ndarray, la: np.ndarray,
               lb: np.ndarray, start: float) -> float:
    """The hazard scale maximizing the log-likelihood of the looks given the tables (golden-section
    search on log beta, within a factor 20 of ``start`` and [1e-3, 1e3])."""
    def f(lg: float) -> float:
        return float(e_step(np.minimum(lr0 - np.exp(lg) * x, 0.0), seg_start, seg_len, la, lb)[1].sum())

    lo, hi = max(np.log(start) - 3.0, np.log(1e-3)), min(np.log(start) + 3.0, np.log(1e3))
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = f(a), f(b)
    for _ in range(14):
        if fa > fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = f(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = f(b)
    return float(np.exp((lo + hi) / 2.0))


def _m_step(out: np.ndarray, b: np.ndarray, w: np.ndarray, n_out: int, n_bin: int, min_count: float,
            start: np.ndarray | None = None, strength: float = 0.0) -> np.ndarray:
    """Outcome shares per bin from weighted counts: Laplace-smoothed, or with ``strength``
    pseudo-looks distributed as ``start`` (MAP); a bin with < ``min_count`` looks takes the
    overall shares (of counts plus pseudo-counts)."""
    n = np.zeros((n_out, n_bin))
    np.add.at(n, (out, b), w)
    if strength > 0 and start is not None:
        n = n + strength * start / start.sum(0, keepdims=True)
    else:
        n = n + 1.0
    tot = n.sum(0)
    share = n / tot
    overall = n.sum(1) / tot.sum()
    raw = tot - (strength if strength > 0 and start is not None else n_out)
    return np.clip(np.where(raw >= min_count, share, overall[:, None]), RATE_LO, RATE_HI)
