"""The bank's bulk paths: which filters a call touches, block iteration, the hazard kernel.

``FilterBank`` (``persistence.filter``) processes any subset of its N filters in cache-sized
blocks; this module holds the pieces those loops share and nothing of the filter's maths beyond
the hazard ``x(t) = ((t - t0) / lam) ** k``. Private to ``persistence.filter``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

# Arguments of exp stay in [LOG_MIN, LOG_MAX], numpy's fast (SIMD) range.
LOG_MIN = -700.0
LOG_MAX = 690.0
# Smallest accepted detector error rate: 1/p must stay finite.
RATE_MIN = 1e-300


class Selection:
    """Which filters a call touches: a contiguous range (views) or an int array (gather/scatter)."""

    __slots__ = ("idx", "m", "scalar", "start")

    def __init__(self, m: int, start: int = 0, idx: NDArray[np.intp] | None = None, scalar: bool = False):
        self.m = m
        self.start = start
        self.idx = idx
        self.scalar = scalar

    def filter_of(self, pos: int) -> int:
        return int(self.idx[pos]) if self.idx is not None else self.start + pos

    def take(self, arr: NDArray[Any]) -> NDArray[Any]:
        """arr at the selected filters: a view for a range, a copy for an index array."""
        if self.idx is None:
            return arr[self.start : self.start + self.m]
        return arr[self.idx]

    def block(self, s: int, e: int) -> slice | NDArray[np.intp]:
        if self.idx is None:
            return slice(self.start + s, self.start + e)
        return self.idx[s:e]

    def ordered(self, block: int) -> tuple[Selection, NDArray[np.intp] | None]:
        """The same filters in increasing order, as a range when they form one.

        Returns (selection, order); order (None when unchanged) permutes per-filter inputs into
        the new order. Random gathers over a large bank thrash the TLB and sorted ones do not,
        so unsorted index arrays longer than ``block`` are sorted first.
        """
        idx = self.idx
        if idx is None or self.m <= 1:
            return self, None
        order = None
        increasing = bool((idx[1:] > idx[:-1]).all())
        if not increasing and self.m > block:
            order = np.argsort(idx)
            idx = idx[order]
            increasing = bool((idx[1:] > idx[:-1]).all())
        if increasing and int(idx[-1]) - int(idx[0]) == self.m - 1:
            return Selection(self.m, start=int(idx[0])), order
        return Selection(self.m, idx=idx), order


def hazard(t: Any, t0: NDArray[np.float64], log_lam: NDArray[np.float64], k: NDArray[np.float64],
            out: NDArray[np.float64]) -> NDArray[np.float64]:
    """x(t) = ((t - t0) / lam) ** k into `out`, as exp(k (log(t - t0) - log lam)), the exponent
    clipped to [-700, 690].

    np.power takes a ~20x slower path wherever its result overflows or is subnormal, which sharp
    priors (large k) hit both early and late; log and exp in their normal range stay fast. The
    clip changes nothing that matters: x < 1e-304 is 0 and x > 1e299 means S(t) = 0.
    """
    np.subtract(t, t0, out=out)
    np.log(out, out=out)  # -inf at t == t0, clipped below
    np.subtract(out, log_lam, out=out)
    np.multiply(out, k, out=out)
    np.clip(out, LOG_MIN, LOG_MAX, out=out)
    return np.exp(out, out=out)


def block_of(value: Any, s: int, e: int) -> Any:
    return value[s:e] if isinstance(value, np.ndarray) else value


def permuted(value: Any, order: NDArray[np.intp] | None) -> Any:
    return value[order] if order is not None and isinstance(value, np.ndarray) else value


def read_only(a: NDArray[Any]) -> NDArray[Any]:
    v = a.view()
    v.flags.writeable = False
    return v
