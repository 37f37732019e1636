"""The persistence filter (Rosen, Mason, Leonard 2016): P(a feature is still there | detections).

A feature is first seen at ``t0``; its survival time ``T`` (elapsed since t0) has a Weibull prior
``S(t) = P(T > t) = exp(-x(t))`` with the cumulative hazard ``x(t) = ((t - t0) / lam) ** k``. A
detector reports ``y = 1`` (seen) or ``0`` (not seen) with miss rate ``P_M = P(y=0 | present)`` and
false-alarm rate ``P_F = P(y=1 | absent)``. After observations ``y_1..y_N`` at ``t_1 <= .. <= t_N``
(``t_0 := t0``) the posterior for ``t >= t_N`` is ``p(X_t = 1 | Y) = L_N S(t) / p(Y)`` with
``L_N = prod_j p(y_j | present)``, ``p(Y) = Lambda_N + L_N S(t_N)``, and the paper's recursion

    Lambda_{N+1} = p(y_{N+1} | absent) [Lambda_N + L_N (S(t_N) - S(t_{N+1}))]
    L_{N+1}      = p(y_{N+1} | present) L_N.

State kept per filter, in log space:

* ``log_lik``   = log L_N
* ``log_ratio`` = log L_N - log p(Y), so that ``p(X_t = 1 | Y) = exp(log_ratio - x(t))``.

``log_evidence = log_lik - log_ratio`` and ``log_lower = log Lambda_N`` are exact transforms of
this state (read-only properties). With ``r = p(y | absent) / p(y | present)`` and
``u = log_ratio_N - x(t_{N+1}) <= 0``, dividing ``p(Y_{1:N+1}) = Lambda_{N+1} + L_{N+1}
S(t_{N+1})`` by ``p(y | present) p(Y_{1:N})`` gives ``exp(u) - r expm1(u)``, so

    log_ratio_{N+1} = log_ratio_N - log(exp(u) - r * expm1(u)),

(the paper's ``log Lambda`` and ``log p(Y)`` recursions folded into one: ``exp(u)`` is the
share of the evidence with survival past t_{N+1}, ``-expm1(u)`` the share with survival ending
before it, which the new observation re-weights by ``r``). Both terms inside the log are >= 0, so
nothing cancels and it never forms ``1 - S``; only the hazard ``x`` is used, never ``S``, so a
prior decayed to ``S(t) < 1e-300`` is fine; and no interval mass ``S(t_i) - S(t_{i+1})`` is formed,
so an observation at t0 or several at the same time (zero-width intervals, mass 0) need no
special case and no ``-inf - -inf`` can arise. ``u`` is clipped to [-700, 0]: below -700,
``exp(u) < 1e-304`` is negligible next to ``r`` (rates must be >= 1e-300). It costs one exp, one expm1 and
one log per observation instead of two logaddexp (numpy's logaddexp runs ~20x slower than exp).

``FilterBank`` holds N filters as flat arrays and updates/predicts any subset in one vectorized
call, processed in cache-sized blocks (no Python loop over filters; the block machinery is in
``persistence.filter_blocks``). ``PersistenceFilter`` is a scalar view on a bank of one. Times are
float seconds on the dataset clock.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from presist.persistence.atomic import atomic_open
from presist.persistence.filter_blocks import LOG_MIN, RATE_MIN, Selection, block_of, hazard, permuted, read_only
from presist.persistence.weibull import check_weibull_params, weibull_from_quantiles

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "FilterBank", "PersistenceFilter"]

FORMAT_NAME = "presist.FilterBank"
FORMAT_VERSION = 1

_PRIOR_FIELDS = ("k", "lam", "t0")
_STATE_FIELDS = ("log_lik", "log_ratio", "last_time", "n_obs")
_FIELDS = _PRIOR_FIELDS + _STATE_FIELDS

IndexLike = int | slice | ArrayLike | None

# Elements per block: the dozen block-sized float64 arrays an update touches stay near L2, and
# Python's per-call overhead stays small next to the arithmetic.
_BLOCK = 1 << 15


class FilterBank:
    """N persistence filters with Weibull priors, stored as flat arrays.

    ``FilterBank(k, lam, t0)`` broadcasts k, lam (seconds) and t0 (seconds) to one length N (or
    to ``n`` when given). Read-only array views: ``k, lam, t0`` (prior) and ``log_lik,
    log_ratio, last_time, n_obs`` (state); ``log_evidence``, ``log_lower`` and
    ``log_post_last`` are computed from them. State changes only through ``update``.

    ``update(index, detected, t, p_miss, p_false)``: every argument broadcasts against the
    filters ``index`` selects (None = all, a slice, an int, an int array, or a boolean mask), so
    one call updates many filters, each at its own time with its own rates. An int array may name
    a filter more than once: its observations are applied in the order given (the call runs in
    rounds of distinct filters). Everything is validated before any state changes, so a call
    that raises leaves the bank as it was.
    """

    def __init__(self, k: ArrayLike, lam: ArrayLike, t0: ArrayLike = 0.0, *, n: int | None = None):
        arrays = {}
        for name, value in (("k", k), ("lam", lam), ("t0", t0)):
            try:
                a = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"FilterBank: {name} must be numbers, got {value!r}") from exc
            if a.ndim > 1:
                raise ValueError(f"FilterBank: {name} must be a scalar or 1-D array, got shape {a.shape}")
            arrays[name] = a
        shapes = [a.shape for a in arrays.values()] + ([(int(n),)] if n is not None else [])
        try:
            shape = np.broadcast_shapes(*shapes)
        except ValueError as exc:
            desc = ", ".join(f"{name} {a.shape}" for name, a in arrays.items())
            extra = f", n={n}" if n is not None else ""
            raise ValueError(f"FilterBank: mismatched array lengths: {desc}{extra}") from exc
        size = int(shape[0]) if shape else 1
        fields = {name: np.broadcast_to(arrays[name], (size,)).astype(np.float64) for name in _PRIOR_FIELDS}
        check_weibull_params(fields["k"], fields["lam"], "FilterBank")
        bad_t0 = ~np.isfinite(fields["t0"])
        if bad_t0.any():
            i = int(np.flatnonzero(bad_t0)[0])
            raise ValueError(
                f"FilterBank: t0 must be finite seconds: {int(bad_t0.sum())} bad, first at index {i} "
                f"(t0={fields['t0'][i]!r})"
            )
        fields["log_lik"] = np.zeros(size)
        fields["log_ratio"] = np.zeros(size)
        fields["last_time"] = fields["t0"].copy()
        fields["n_obs"] = np.zeros(size, dtype=np.int64)
        self._set_fields(fields)

    def _set_fields(self, fields: Mapping[str, NDArray[Any]]) -> None:
        """Take ownership of validated arrays and derive the caches."""
        for name in _FIELDS:
            setattr(self, "_" + name, fields[name])
        self._log_lam = np.log(self._lam)
        # Any t >= this is at or after every filter's last observation (skips a full check).
        self._last_max = float(self._last_time.max(initial=-np.inf))

    # ------------------------------------------------------------------ public arrays
    @property
    def k(self) -> NDArray[np.float64]:
        """Weibull shape per filter."""
        return read_only(self._k)

    @property
    def lam(self) -> NDArray[np.float64]:
        """Weibull scale per filter (seconds)."""
        return read_only(self._lam)

    @property
    def t0(self) -> NDArray[np.float64]:
        """Time each filter's feature was first seen (seconds); the prior runs from here."""
        return read_only(self._t0)

    @property
    def log_lik(self) -> NDArray[np.float64]:
        """log L_N = sum_j log p(y_j | present)."""
        return read_only(self._log_lik)

    @property
    def log_ratio(self) -> NDArray[np.float64]:
        """log L_N - log p(Y), so that p(X_t = 1 | Y) = exp(log_ratio - x(t)) for t >= last_time."""
        return read_only(self._log_ratio)

    @property
    def last_time(self) -> NDArray[np.float64]:
        """Time of the last observation (t0 before any)."""
        return read_only(self._last_time)

    @property
    def n_obs(self) -> NDArray[np.int64]:
        """Number of observations folded in."""
        return read_only(self._n_obs)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_quantiles(cls, q25: ArrayLike, q75: ArrayLike, t0: ArrayLike = 0.0, *, n: int | None = None) -> FilterBank:
        """Bank whose priors have S(q25) = 0.75 and S(q75) = 0.25 (elapsed seconds since t0)."""
        k, lam = weibull_from_quantiles(np.atleast_1d(np.asarray(q25, dtype=np.float64)),
                                        np.atleast_1d(np.asarray(q75, dtype=np.float64)))
        return cls(k, lam, t0, n=n)

    @classmethod
    def _from_fields(cls, fields: Mapping[str, NDArray[Any]]) -> FilterBank:
        bank = cls.__new__(cls)
        bank._set_fields(fields)
        return bank

    @classmethod
    def concat(cls, banks: Sequence[FilterBank]) -> FilterBank:
        """One bank holding the filters of `banks` in order (arrays copied)."""
        if not banks:
            raise ValueError("FilterBank.concat: need at least one bank")
        return cls._from_fields({name: np.concatenate([getattr(b, "_" + name) for b in banks]) for name in _FIELDS})

    def subset(self, index: IndexLike) -> FilterBank:
        """A new bank with copies of the selected filters, in the order of `index`."""
        sel = self._select(index)
        return self._from_fields({name: np.array(sel.take(getattr(self, "_" + name))) for name in _FIELDS})

    def copy(self) -> FilterBank:
        return self.subset(None)

    def __len__(self) -> int:
        return int(self._k.shape[0])

    def __repr__(self) -> str:
        return f"FilterBank(n={len(self)}, observations={int(self._n_obs.sum())})"

    # ------------------------------------------------------------------ derived state
    def _x_last(self) -> NDArray[np.float64]:
        with np.errstate(divide="ignore"):
            return hazard(self._last_time, self._t0, self._log_lam, self._k, np.empty(len(self)))

    @property
    def log_evidence(self) -> NDArray[np.float64]:
        """log p(Y_1..N) per filter (0 before any observation)."""
        out = self._log_lik - self._log_ratio
        return np.minimum(out, 0.0, out=out)

    @property
    def log_post_last(self) -> NDArray[np.float64]:
        """log p(X = 1 | Y) at each filter's last observation time."""
        out = self._log_ratio - self._x_last()
        return np.minimum(out, 0.0, out=out)

    @property
    def log_lower(self) -> NDArray[np.float64]:
        """log Lambda_N: the evidence from survival times ending before the last observation."""
        # Lambda_N = p(Y) - L_N S(t_N) = p(Y) (1 - exp(log_post_last)); -inf when it is 0.
        with np.errstate(divide="ignore"):
            out = np.log(-np.expm1(self.log_post_last))
        out += self.log_evidence
        return out

    def prior_survival(self, t: ArrayLike, index: IndexLike = None) -> NDArray[np.float64]:
        """The prior S(t - t0) alone (no observations), for t >= t0."""
        sel = self._select(index)
        tt = self._param("t", t, sel)
        t0 = sel.take(self._t0)
        with np.errstate(invalid="ignore"):
            bad = ~(np.asarray(tt) >= t0) | ~np.isfinite(tt)
        if np.any(bad):
            pos = int(np.flatnonzero(np.broadcast_to(bad, t0.shape))[0])
            tv = float(np.broadcast_to(np.asarray(tt, dtype=np.float64), t0.shape)[pos])
            raise ValueError(f"FilterBank.prior_survival: t must be finite and >= t0: first bad at filter "
                             f"{sel.filter_of(pos)} (t={tv!r}, t0={float(t0[pos])!r})")
        with np.errstate(divide="ignore"):
            x = hazard(tt, t0, sel.take(self._log_lam), sel.take(self._k), np.empty(sel.m))
        out = np.exp(np.negative(x, out=x), out=x)
        return out.reshape(()) if sel.scalar else out

    # ------------------------------------------------------------------ index / argument checks
    def _select(self, index: IndexLike) -> Selection:
        n = len(self)
        if index is None:
            return Selection(n)
        if isinstance(index, slice):
            start, stop, step = index.indices(n)
            if step == 1:
                return Selection(max(stop - start, 0), start=start)
            return Selection(len(range(start, stop, step)), idx=np.arange(start, stop, step, dtype=np.intp))
        if isinstance(index, (int, np.integer)) and not isinstance(index, (bool, np.bool_)):
            i = int(index)
            if not 0 <= i < n:
                raise ValueError(f"FilterBank: index {i} out of range for a bank of {n} filters (valid: 0..{n - 1})")
            return Selection(1, start=i, scalar=True)
        arr = np.asarray(index)
        if arr.dtype == np.bool_:
            if arr.shape != (n,):
                raise ValueError(f"FilterBank: a boolean index must have shape ({n},), got {arr.shape}")
            idx = np.flatnonzero(arr)
            return Selection(idx.size, idx=idx)
        if arr.ndim != 1:
            raise ValueError(f"FilterBank: an index array must be 1-D, got shape {arr.shape}")
        if arr.size == 0:
            return Selection(0, idx=np.zeros(0, dtype=np.intp))
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"FilterBank: index must be None, a slice, an int or an int array, got dtype {arr.dtype}")
        bad = (arr < 0) | (arr >= n)
        if bad.any():
            pos = np.flatnonzero(bad)
            raise ValueError(
                f"FilterBank: index out of range for a bank of {n} filters (valid: 0..{n - 1}): "
                f"{pos.size} bad, first at position {int(pos[0])} (index {int(arr[pos[0]])})"
            )
        return Selection(arr.size, idx=arr.astype(np.intp, copy=False))

    @staticmethod
    def _param(name: str, value: ArrayLike, sel: Selection) -> Any:
        """A python float, or a float64 array of length sel.m."""
        if isinstance(value, (float, int)) and not isinstance(value, bool):
            return float(value)
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"FilterBank: {name} must be numbers, got {value!r}") from exc
        if a.ndim == 0 or a.shape == (1,):
            return float(a.reshape(()))
        if a.shape != (sel.m,):
            raise ValueError(
                f"FilterBank: mismatched array lengths: {name} has shape {a.shape} but the index "
                f"selects {sel.m} filters (pass a scalar or an array of length {sel.m})"
            )
        return a

    @staticmethod
    def _detected(value: ArrayLike, sel: Selection) -> Any:
        """A python bool, or a bool array of length sel.m."""
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        a = np.asarray(value)
        if a.dtype != np.bool_:
            if not np.issubdtype(a.dtype, np.integer) or ((a != 0) & (a != 1)).any():
                shown = np.unique(a)[:5].tolist() if a.dtype.kind in "iuf" else repr(value)[:60]
                raise ValueError(f"FilterBank: detected must be booleans (or integers 0/1), got {a.dtype} values {shown}")
            a = a.astype(np.bool_)
        if a.ndim == 0 or a.shape == (1,):
            return bool(a.reshape(()))
        if a.shape != (sel.m,):
            raise ValueError(
                f"FilterBank: mismatched array lengths: detected has shape {a.shape} but the index "
                f"selects {sel.m} filters (pass a scalar or an array of length {sel.m})"
            )
        return a

    @staticmethod
    def _check_rate(name: str, p: Any, sel: Selection) -> None:
        rule = "must be in (0, 1) and finite (a detector error rate; at least 1e-300)"
        if isinstance(p, float):
            if not RATE_MIN <= p < 1.0:
                raise ValueError(f"FilterBank: {name}={p!r} {rule}")
            return
        with np.errstate(invalid="ignore"):
            bad = ~((p >= RATE_MIN) & (p < 1.0))
        if bad.any():
            pos = np.flatnonzero(bad)
            raise ValueError(
                f"FilterBank: {name} {rule}: {pos.size} bad, "
                f"first at filter {sel.filter_of(int(pos[0]))} ({name}={float(p[pos[0]])!r})"
            )

    def _time_error(self, what: str, t: Any, last: NDArray[np.float64], sel: Selection,
                    prev_label: str | None = None) -> ValueError:
        tt = np.broadcast_to(np.asarray(t, dtype=np.float64), last.shape)
        with np.errstate(invalid="ignore"):
            bad = ~((tt >= last) & (tt < np.inf))
        pos = np.flatnonzero(bad)
        p = int(pos[0])
        f = sel.filter_of(p)
        tv = float(tt[p])
        if not math.isfinite(tv):
            why = "is not finite"
        elif prev_label is not None:
            why = f"is before {prev_label} ({float(last[p])!r})"
        elif self._n_obs[f] == 0:
            why = f"is before the filter's t0 ({float(last[p])!r})"
        else:
            why = f"is before the filter's last observation time ({float(last[p])!r})"
        return ValueError(
            f"FilterBank.{what}: t must be finite and >= the filter's last observation time (and t0); "
            f"observations and predictions go forward in time: {pos.size} bad, first at filter {f}: "
            f"t={tv!r} {why}"
        )

    def _check_times(self, what: str, t: Any, sel: Selection) -> float:
        """Raise unless every t is finite and >= its filter's last_time; returns max(t)."""
        if isinstance(t, float):
            if math.isfinite(t) and t >= self._last_max:
                return t
            last = sel.take(self._last_time)
            if not (math.isfinite(t) and t >= last.max(initial=-np.inf)):
                raise self._time_error(what, t, last, sel)
            return t
        t_max = float(t.max(initial=-np.inf))
        # max() is NaN when any entry is, so `< inf` also rejects NaN.
        last = sel.take(self._last_time)
        if not t_max < np.inf or not np.greater_equal(t, last).all():
            raise self._time_error(what, t, last, sel)
        return t_max

    # ------------------------------------------------------------------ prediction
    def predict(self, t: ArrayLike, index: IndexLike = None) -> NDArray[np.float64]:
        """p(X_t = 1 | observations) for the selected filters, each at its t (>= its last_time).

        Returns an array of the selection's length (0-d for an int index) with values in
        [exp(-700), 1]: probabilities below ~1e-304 are not resolved (numpy's exp is ~100x
        slower where its result is subnormal).
        """
        sel0 = self._select(index)
        t_in = self._param("t", t, sel0)
        m = sel0.m
        if m == 0:
            return np.empty(0)
        # A t at or after every last observation needs no per-filter check; otherwise check
        # block by block, on data the block reads anyway (predict changes nothing, so raising
        # midway is fine).
        check = not (isinstance(t_in, float) and math.isfinite(t_in) and t_in >= self._last_max)
        sel, order = sel0.ordered(_BLOCK)
        tt = permuted(t_in, order)
        out = np.empty(m)
        contiguous = sel.idx is None
        with np.errstate(divide="ignore"):
            for s in range(0, m, _BLOCK):
                e = min(m, s + _BLOCK)
                g = sel.block(s, e)
                o = out[s:e]
                tb = block_of(tt, s, e)
                if contiguous:
                    k, log_lam, t0 = self._k[g], self._log_lam[g], self._t0[g]
                    lr, last = self._log_ratio[g], (self._last_time[g] if check else None)
                else:
                    k, log_lam, t0 = self._k.take(g), self._log_lam.take(g), self._t0.take(g)
                    lr, last = self._log_ratio.take(g), (self._last_time.take(g) if check else None)
                if check and not (np.max(tb) < np.inf and np.greater_equal(tb, last).all()):
                    raise self._time_error("predict", t_in, sel0.take(self._last_time), sel0)
                hazard(tb, t0, log_lam, k, o)
                np.subtract(lr, o, out=o)
                # log p <= 0 up to rounding (p(Y) >= L_N S(t_N) >= L_N S(t)).
                np.clip(o, LOG_MIN, 0.0, out=o)
                np.exp(o, out=o)
        if order is not None:
            unsorted = np.empty_like(out)
            unsorted[order] = out
            out = unsorted
        return out.reshape(()) if sel0.scalar else out

    # ------------------------------------------------------------------ update
    def predict_clamped(self, t: float, index: IndexLike = None) -> NDArray[np.float64]:
        """``predict`` at max(t, last_time) per filter: a filter last observed after ``t`` gives its
        posterior at that observation instead of raising (a map queried before its own last sightings)."""
        if index is None or isinstance(index, slice):
            last = self._last_time if index is None else self._last_time[index]
        else:
            idx = np.asarray(index)
            # boolean masks select rows; anything else is integer rows (validated by predict)
            last = self._last_time[idx] if idx.dtype == bool else self._last_time[idx.astype(np.intp)]
        return self.predict(np.maximum(float(t), last), index)

    def update(self, index: IndexLike, detected: ArrayLike, t: ArrayLike, p_miss: ArrayLike, p_false: ArrayLike) -> None:
        """Fold one observation into each selected filter (see the class docstring).

        detected: True where the feature was seen. t: observation time (seconds, >= the filter's
        last observation). p_miss = P(not seen | present), p_false = P(seen | absent).
        """
        sel = self._select(index)
        if sel.m == 0:
            return
        det = self._detected(detected, sel)
        tt = self._param("t", t, sel)
        pm = self._param("p_miss", p_miss, sel)
        pf = self._param("p_false", p_false, sel)
        self._check_rate("p_miss", pm, sel)
        self._check_rate("p_false", pf, sel)
        if sel.idx is not None and sel.m > 1 and self._has_duplicates(sel.idx):
            t_max = self._update_in_rounds(sel, det, tt, pm, pf)
        else:
            t_max = self._check_times("update", tt, sel)
            self._apply(sel, det, tt, pm, pf)
        self._last_max = max(self._last_max, t_max)

    def _has_duplicates(self, idx: NDArray[np.intp]) -> bool:
        n = len(self)
        if 8 * idx.size >= n:
            return bool(np.bincount(idx, minlength=n).max() > 1)
        s = np.sort(idx)
        return bool((s[1:] == s[:-1]).any())

    def _update_in_rounds(self, sel: Selection, det: Any, t: Any, pm: Any, pf: Any) -> float:
        """A filter named several times: validate the whole sequence, then apply round by round."""
        idx = sel.idx
        m = sel.m
        order = np.argsort(idx, kind="stable")
        s_idx = idx[order]
        first = np.ones(m, dtype=bool)
        first[1:] = s_idx[1:] != s_idx[:-1]
        starts = np.flatnonzero(first)
        rank_sorted = np.arange(m) - np.repeat(starts, np.diff(np.append(starts, m)))
        rank = np.empty(m, dtype=np.intp)
        rank[order] = rank_sorted
        # Each observation must not precede the previous one for the same filter.
        t_arr = np.broadcast_to(np.asarray(t, dtype=np.float64), (m,))
        t_sorted = t_arr[order]
        prev = np.where(first, self._last_time[s_idx], np.roll(t_sorted, 1))
        with np.errstate(invalid="ignore"):
            bad_sorted = ~((t_sorted >= prev) & (t_sorted < np.inf))
        if bad_sorted.any():
            j = int(np.flatnonzero(bad_sorted)[0])
            p = int(order[j])
            label = None if first[j] else f"the earlier observation of this filter at position {int(order[j - 1])} of the call"
            err = self._time_error("update", t_arr[p], prev[j : j + 1], Selection(1, idx=idx[p : p + 1]), prev_label=label)
            raise ValueError(f"{err} (position {p} of the call; {int(bad_sorted.sum())} bad in all)")

        def part(value: Any, pos: NDArray[np.intp]) -> Any:
            return value[pos] if isinstance(value, np.ndarray) else value

        # Round r holds each filter's r-th observation of this call (distinct filters).
        by_round = np.argsort(rank, kind="stable")
        bounds = np.cumsum(np.bincount(rank))
        for lo, hi in zip(np.concatenate(([0], bounds[:-1])), bounds):
            pos = by_round[lo:hi]
            self._apply(Selection(pos.size, idx=idx[pos]), part(det, pos), part(t, pos), part(pm, pos), part(pf, pos))
        return float(t_arr.max())

    def _apply(self, sel: Selection, det: Any, t: Any, pm: Any, pf: Any) -> None:
        """Update the distinct filters of `sel` (inputs already validated)."""
        sel, order = sel.ordered(_BLOCK)
        det, t, pm, pf = (permuted(v, order) for v in (det, t, pm, pf))
        m = sel.m
        scalar_rates = isinstance(pm, float) and isinstance(pf, float)
        if scalar_rates:
            # log p(y | present) and log r = log p(y | absent) - log p(y | present) per outcome.
            lp_det, lp_miss = math.log1p(-pm), math.log(pm)
            lr_det, lr_miss = math.log(pf) - lp_det, math.log1p(-pf) - lp_miss
        contiguous = sel.idx is None
        nb = min(m, _BLOCK)
        u_buf, a_buf, r_buf, lp_buf, d_buf = (np.empty(nb) for _ in range(5))
        with np.errstate(divide="ignore"):
            for s in range(0, m, _BLOCK):
                e = min(m, s + _BLOCK)
                nbk = e - s
                g = sel.block(s, e)
                if contiguous:
                    k, log_lam, t0 = self._k[g], self._log_lam[g], self._t0[g]
                    lr, ll = self._log_ratio[g], self._log_lik[g]
                else:
                    k, log_lam, t0 = self._k.take(g), self._log_lam.take(g), self._t0.take(g)
                    lr, ll = self._log_ratio.take(g), self._log_lik.take(g)
                tb, db = block_of(t, s, e), block_of(det, s, e)
                r, lp = r_buf[:nbk], lp_buf[:nbk]
                if scalar_rates and not isinstance(db, np.ndarray):
                    r, lp = (math.exp(lr_det), lp_det) if db else (math.exp(lr_miss), lp_miss)
                elif scalar_rates:
                    # Per-filter outcome as a + d (b - a), d in {0, 1}: the rounding is that of
                    # one addition, ~1e-16 of |log p|, far below the rates' own precision.
                    d = d_buf[:nbk]
                    np.copyto(d, db)
                    np.multiply(d, lr_det - lr_miss, out=r)
                    np.add(r, lr_miss, out=r)
                    np.exp(r, out=r)
                    np.multiply(d, lp_det - lp_miss, out=lp)
                    np.add(lp, lp_miss, out=lp)
                else:
                    self._outcome_terms(db, block_of(pm, s, e), block_of(pf, s, e), r, lp, d_buf[:nbk])
                u, a = u_buf[:nbk], a_buf[:nbk]
                hazard(tb, t0, log_lam, k, u)  # x(t_{N+1})
                # u = log_ratio_N - x(t_{N+1}) = log of the share of p(Y) surviving past
                # t_{N+1}, <= 0. Below -700, e^u is negligible next to r >= 1e-300 (and
                # numpy's exp would leave its fast path).
                np.subtract(lr, u, out=u)
                np.clip(u, LOG_MIN, 0.0, out=u)
                # log_ratio_{N+1} = log_ratio_N - log(e^u - r expm1(u)); both terms >= 0.
                np.exp(u, out=a)
                np.expm1(u, out=u)
                np.multiply(u, r, out=u)
                np.subtract(a, u, out=a)
                np.log(a, out=a)
                if contiguous:
                    np.subtract(lr, a, out=lr)
                    ll += lp
                    self._last_time[g] = tb
                    self._n_obs[g] += 1
                else:
                    self._log_ratio[g] = np.subtract(lr, a, out=a)
                    self._log_lik[g] = ll + lp
                    self._last_time[g] = tb
                    # n_obs[g] += 1 on a fancy index is several times slower than this.
                    self._n_obs[g] = self._n_obs.take(g) + 1

    @staticmethod
    def _outcome_terms(det: Any, pm: Any, pf: Any, r: NDArray[np.float64], lp: NDArray[np.float64],
                       d: NDArray[np.float64]) -> None:
        """Per-filter rates: r = p(y | absent) / p(y | present) and lp = log p(y | present)."""
        present, absent = lp, d  # p(y | present) into lp, p(y | absent) into d, in place
        if isinstance(det, np.ndarray):
            # p(y|present) = pm + det (1 - 2 pm), p(y|absent) = pf + (1 - det) (1 - 2 pf): the
            # small rate is taken exactly and its complement 1 - p with absolute rounding ~1e-16
            # on a value >= 0.5 when p is small, so either way the relative error is ~1e-16.
            np.copyto(r, det)
            np.multiply(pm, -2.0, out=present)
            np.add(present, 1.0, out=present)
            np.multiply(present, r, out=present)
            np.add(present, pm, out=present)
            np.subtract(1.0, r, out=r)
            np.multiply(pf, -2.0, out=absent)
            np.add(absent, 1.0, out=absent)
            np.multiply(absent, r, out=absent)
            np.add(absent, pf, out=absent)
        else:
            np.copyto(present, np.subtract(1.0, pm) if det else pm)
            np.copyto(absent, pf if det else np.subtract(1.0, pf))
        np.divide(absent, present, out=r)
        np.log(present, out=lp)

    # ------------------------------------------------------------------ state snapshots
    def state(self, index: IndexLike = None) -> dict[str, NDArray[Any]]:
        """Copies of the selected filters' observation state (``log_lik, log_ratio, last_time,
        n_obs``), to put back later with :meth:`set_state`."""
        sel = self._select(index)
        return {name: np.array(sel.take(getattr(self, "_" + name)), copy=True) for name in _STATE_FIELDS}

    def set_state(self, index: IndexLike, state: Mapping[str, ArrayLike]) -> None:
        """Put back a :meth:`state` of the same filters: their observations since are undone.

        An observation that must be *replaced* rather than added (the evidence loop folds a
        session's correlated looks at a point into one effective observation, re-derived after
        each look) is undone this way and applied again. ``index`` must name distinct filters."""
        sel = self._select(index)
        if sel.idx is not None and sel.m > 1 and self._has_duplicates(sel.idx):
            raise ValueError("FilterBank.set_state: index names a filter more than once")
        vals = {}
        for name in _STATE_FIELDS:
            a = np.asarray(state[name])
            if a.shape != (sel.m,):
                raise ValueError(f"FilterBank.set_state: {name} has shape {a.shape}, the index selects {sel.m} filters")
            vals[name] = a
        t0 = sel.take(self._t0)
        if not (np.isfinite(vals["last_time"]).all() and (vals["last_time"] >= t0).all()):
            raise ValueError("FilterBank.set_state: last_time must be finite and >= t0 (a state of other filters?)")
        g = slice(sel.start, sel.start + sel.m) if sel.idx is None else sel.idx
        for name, a in vals.items():
            getattr(self, "_" + name)[g] = a
        # _last_max stays an upper bound of every last_time: still valid for its shortcut.

    # ------------------------------------------------------------------ persistence
    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The arrays that define the bank (copies, e.g. to embed in another .npz); see from_arrays."""
        return {name: getattr(self, "_" + name).copy() for name in _FIELDS}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, ArrayLike], source: str = "arrays") -> FilterBank:
        """Rebuild a bank from to_arrays() output, checking every field; errors name `source`."""
        missing = [name for name in _FIELDS if name not in arrays]
        if missing:
            raise ValueError(f"{source}: missing filter bank field(s) {missing} (write it with FilterBank.save)")
        out: dict[str, NDArray[Any]] = {}
        n = None
        for name in _FIELDS:
            a = np.asarray(arrays[name])
            integer = name == "n_obs"
            kind_ok = a.dtype.kind in ("iu" if integer else "iuf")
            if a.ndim != 1 or not kind_ok:
                raise ValueError(f"{source}: field {name} must be a 1-D {'integer' if integer else 'real'} array, "
                                 f"got shape {a.shape} dtype {a.dtype}")
            if n is None:
                n = a.shape[0]
            elif a.shape[0] != n:
                raise ValueError(f"{source}: mismatched array lengths: field {name} has {a.shape[0]} entries, k has {n}")
            out[name] = np.array(a, dtype=np.int64 if integer else np.float64)
        check_weibull_params(out["k"], out["lam"], source)
        with np.errstate(invalid="ignore"):
            checks = [
                ("t0", ~np.isfinite(out["t0"]), "must be finite"),
                ("last_time", ~(np.isfinite(out["last_time"]) & (out["last_time"] >= out["t0"])), "must be finite and >= t0"),
                ("log_lik", ~((out["log_lik"] <= 0.0) & np.isfinite(out["log_lik"])), "must be finite and <= 0"),
                ("log_ratio", ~np.isfinite(out["log_ratio"]), "must be finite"),
                ("n_obs", out["n_obs"] < 0, "must be >= 0"),
            ]
        for name, bad, rule in checks:
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"{source}: field {name} {rule}: {int(bad.sum())} bad, first at index {i} ({name}={out[name][i]!r})"
                )
        return cls._from_fields(out)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the bank to a .npz (plain arrays, no pickle), atomically."""
        path = Path(path)
        with atomic_open(path, "wb") as f:
            np.savez(f, format=np.array(FORMAT_NAME), version=np.array(FORMAT_VERSION),
                     **{name: getattr(self, "_" + name) for name in _FIELDS})

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FilterBank:
        """Read a bank written by save(); ValueError naming the file for a bad or foreign file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except FileNotFoundError:
            raise
        except (ValueError, OSError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable .npz filter bank ({exc})") from exc
        fmt = arrays.get("format")
        if fmt is None or fmt.dtype.kind != "U" or str(fmt) != FORMAT_NAME:
            raise ValueError(f"{path}: not a presist filter bank (format field {fmt!r}, want {FORMAT_NAME!r})")
        version = arrays.get("version")
        if version is None or version.shape != () or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
            raise ValueError(f"{path}: filter bank format version {version!r}, this code reads {FORMAT_VERSION}")
        return cls.from_arrays(arrays, source=str(path))


class PersistenceFilter:
    """One persistence filter: a scalar view on a FilterBank of one (``.bank``)."""

    def __init__(self, k: float, lam: float, t0: float = 0.0):
        for name, v in (("k", k), ("lam", lam), ("t0", t0)):
            if np.ndim(v) != 0:
                raise ValueError(f"PersistenceFilter: {name} must be a scalar (use FilterBank for arrays), got {v!r}")
        self.bank = FilterBank(k, lam, t0)

    @classmethod
    def from_quantiles(cls, q25: float, q75: float, t0: float = 0.0) -> PersistenceFilter:
        k, lam = weibull_from_quantiles(float(q25), float(q75))
        return cls(k, lam, t0)

    def update(self, detected: bool, t: float, p_miss: float, p_false: float) -> None:
        """Fold in one detector output (True = seen) at time t >= last_time."""
        self.bank.update(0, detected, t, p_miss, p_false)

    def predict(self, t: float) -> float:
        """p(feature still present at t | observations), t >= last_time."""
        return float(self.bank.predict(t, 0))

    def __repr__(self) -> str:
        return (f"PersistenceFilter(k={self.k:g}, lam={self.lam:g}, t0={self.t0:g}, "
                f"n_obs={self.n_obs}, last_time={self.last_time:g})")

    @property
    def k(self) -> float:
        return float(self.bank._k[0])

    @property
    def lam(self) -> float:
        return float(self.bank._lam[0])

    @property
    def t0(self) -> float:
        return float(self.bank._t0[0])

    @property
    def last_time(self) -> float:
        return float(self.bank._last_time[0])

    @property
    def n_obs(self) -> int:
        return int(self.bank._n_obs[0])

    @property
    def log_lik(self) -> float:
        return float(self.bank._log_lik[0])

    @property
    def log_ratio(self) -> float:
        return float(self.bank._log_ratio[0])

    @property
    def log_evidence(self) -> float:
        return float(self.bank.log_evidence[0])

    @property
    def log_lower(self) -> float:
        return float(self.bank.log_lower[0])

    @property
    def log_post_last(self) -> float:
        return float(self.bank.log_post_last[0])


def fold_session_looks(rows: ArrayLike, detected: ArrayLike, t: ArrayLike, p_miss: ArrayLike, p_false: ArrayLike,
                       rho: float) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One session's looks at points (a point may be looked at many times) as one observation per
    point: (rows, t, p_miss, p_false) for ``FilterBank.update(rows, True, t, p_miss, p_false)``.

    The looks of one session at a point (one walk, minutes apart, nearby poses, the same light and
    clutter) are not independent: as equicorrelated looks with correlation ``rho`` they carry the
    evidence of n_eff = n / (1 + (n - 1) rho) independent ones (the design effect; rho 0: every look
    counts, rho 1: one look per session). Their summed log likelihoods are scaled by n_eff / n and
    written as a detection at the point's last look (P_M = 1 - L1, P_F = L0, scaled so that the
    larger is 0.5: only the ratio reaches the posterior), the batch form of the evidence log's
    session fold (``reloc.evidence.fold``)."""
    r = np.asarray(rows, dtype=np.int64).reshape(-1)
    det = np.broadcast_to(np.asarray(detected, dtype=bool), r.shape)
    tt = np.broadcast_to(np.asarray(t, dtype=np.float64), r.shape)
    pm = np.broadcast_to(np.asarray(p_miss, dtype=np.float64), r.shape)
    pf = np.broadcast_to(np.asarray(p_false, dtype=np.float64), r.shape)
    if not 0.0 <= float(rho) <= 1.0:
        raise ValueError(f"rho: a correlation in [0, 1], got {rho}")
    if r.size == 0:
        z = np.zeros(0)
        return np.zeros(0, np.int64), z, z.copy(), z.copy()
    if not (np.all((pm > 0) & (pm < 1)) and np.all((pf > 0) & (pf < 1))):
        raise ValueError("p_miss and p_false must be in (0, 1)")
    u, inv, n = np.unique(r, return_inverse=True, return_counts=True)
    l1 = np.bincount(inv, np.log(np.where(det, 1.0 - pm, pm)), minlength=u.size)
    l0 = np.bincount(inv, np.log(np.where(det, pf, 1.0 - pf)), minlength=u.size)
    t_last = np.full(u.size, -np.inf)
    np.maximum.at(t_last, inv, tt)
    pm_eff, pf_eff = effective_observation(l1, l0, n, rho)
    return u, t_last, pm_eff, pf_eff


def effective_observation(sum_l1: ArrayLike, sum_l0: ArrayLike, n: ArrayLike,
                          rho: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(P_M, P_F) of the one detection that carries n equicorrelated looks' evidence: their summed
    log likelihoods log P(outcome | present) (``sum_l1``) and log P(outcome | departed) (``sum_l0``)
    times n_eff / n = 1 / (1 + (n - 1) rho), scaled so that the larger likelihood is 0.5 (only the
    ratio reaches the posterior, and the scaling keeps it exact when the product of many looks is
    tiny); a detection with P_M = 1 - L1 and P_F = L0 is read by the filter as exactly those
    likelihoods. Shared by the batch fold above and the evidence log's online one."""
    f = 1.0 / (1.0 + (np.asarray(n) - 1) * float(rho))
    a1, a0 = np.asarray(sum_l1) * f, np.asarray(sum_l0) * f
    top = np.maximum(a1, a0) + math.log(2.0)
    g1 = np.exp(np.maximum(a1 - top, -690.0))
    g0 = np.exp(np.maximum(a0 - top, -690.0))
    return 1.0 - g1, g0
