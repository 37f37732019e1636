"""Weibull survival priors built from two quantiles of the time an object stays put.

A prior is ``S(t) = P(T > t) = exp(-(t / lam) ** k)`` for the elapsed time ``t >= 0`` (seconds)
since the object was first seen. A priors source gives two quantiles: ``q25``, the elapsed time by
which a quarter of such objects have left (``S(q25) = 0.75``) and ``q75``, the time by which three
quarters have left (``S(q75) = 0.25``). Two quantiles fix the two Weibull parameters in closed form.

Every function takes python scalars or numpy arrays (broadcasting) and returns python floats when
all inputs are scalars, arrays otherwise. Bad input raises ``ValueError`` naming the bad entries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "A25",
    "A75",
    "WeibullPrior",
    "check_weibull_params",
    "log_survival",
    "quantile",
    "survival",
    "weibull_from_quantiles",
]

# a_tau = ln(-ln(1 - tau)): with S(q_tau) = 1 - tau, k (ln q_tau - ln lam) = a_tau.
A25: float = math.log(-math.log(0.75))
A75: float = math.log(-math.log(0.25))

FloatOrArray = float | NDArray[np.float64]


def _to_float(name: str, value: ArrayLike) -> tuple[NDArray[np.float64], bool]:
    """`value` as a float64 array, and whether it was a scalar (python number or 0-d)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from exc
    return arr, arr.ndim == 0


def _fmt_index(flat: int, shape: tuple[int, ...]) -> str:
    if len(shape) <= 1:
        return str(flat)
    return str(tuple(int(i) for i in np.unravel_index(flat, shape)))


def _bad_entries(
    bad: NDArray[np.bool_], rule: str, arrays: dict[str, NDArray[np.float64]], scalar: bool
) -> str:
    """One clause describing which entries break `rule`, with the values of the first one."""
    if scalar:
        values = ", ".join(f"{k}={float(v)!r}" for k, v in arrays.items())
        return f"{rule} (got {values})"
    flat = np.flatnonzero(bad)
    first = int(flat[0])
    values = ", ".join(f"{k}={float(v.reshape(-1)[first])!r}" for k, v in arrays.items())
    return (
        f"{rule}: {flat.size} of {bad.size} entries bad, first at index "
        f"{_fmt_index(first, bad.shape)} ({values})"
    )


def _raise_if_bad(
    where: str,
    checks: list[tuple[NDArray[np.bool_], str]],
    arrays: dict[str, NDArray[np.float64]],
    scalar: bool,
) -> None:
    clauses = [_bad_entries(bad, rule, arrays, scalar) for bad, rule in checks if bad.any()]
    if clauses:
        raise ValueError(f"{where}: " + "; ".join(clauses))


def _broadcast(where: str, named: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    try:
        out = np.broadcast_arrays(*named.values())
    except ValueError as exc:
        shapes = ", ".join(f"{k} {v.shape}" for k, v in named.items())
        raise ValueError(f"{where}: shapes do not broadcast: {shapes}") from exc
    return dict(zip(named, out))


def check_weibull_params(k: ArrayLike, lam: ArrayLike, where: str = "weibull") -> None:
    """Raise ValueError unless every k and lam is finite and > 0."""
    ka, ks = _to_float("k", k)
    la, ls = _to_float("lam", lam)
    arrs = _broadcast(where, {"k": ka, "lam": la})
    with np.errstate(invalid="ignore"):
        checks = [
            (~(np.isfinite(arrs["k"]) & (arrs["k"] > 0)), "k must be finite and > 0"),
            (~(np.isfinite(arrs["lam"]) & (arrs["lam"] > 0)), "lam must be finite and > 0 (seconds)"),
        ]
    _raise_if_bad(where, checks, arrs, ks and ls)


def _result(value: NDArray[np.float64], scalar: bool) -> FloatOrArray:
    return float(value) if scalar else value


@overload
def weibull_from_quantiles(q25: float, q75: float) -> tuple[float, float]: ...
@overload
def weibull_from_quantiles(q25: ArrayLike, q75: ArrayLike) -> tuple[Any, Any]: ...
def weibull_from_quantiles(q25: ArrayLike, q75: ArrayLike) -> tuple[Any, Any]:
    """Weibull (k, lam) with S(q25) = 0.75 and S(q75) = 0.25 (times in seconds).

    Needs 0 < q25 < q75, both finite. Returns python floats for scalar input, arrays otherwise.
    """
    where = "weibull_from_quantiles"
    a, sa = _to_float("q25", q25)
    b, sb = _to_float("q75", q75)
    arrs = _broadcast(where, {"q25": a, "q75": b})
    a, b = arrs["q25"], arrs["q75"]
    scalar = sa and sb
    with np.errstate(invalid="ignore"):
        bad_q25 = ~(np.isfinite(a) & (a > 0))
        bad_q75 = ~np.isfinite(b) | (~bad_q25 & ~(b > a))
    _raise_if_bad(
        where,
        [
            (bad_q25, "q25 must be finite and > 0 seconds"),
            (bad_q75, "q75 must be finite and > q25 (q25 is when 25% have left, q75 when 75% have)"),
        ],
        arrs,
        scalar,
    )
    log_a = np.log(a)
    with np.errstate(divide="ignore", over="ignore"):
        k = (A75 - A25) / (np.log(b) - log_a)
    # q75 within an ulp or so of q25 makes ln q75 - ln q25 round to 0: no finite shape.
    _raise_if_bad(
        where,
        [(~np.isfinite(k), "q75 is too close to q25 for a finite Weibull shape k; widen the interval")],
        arrs,
        scalar,
    )
    lam = np.exp(log_a - A25 / k)
    return _result(k, scalar), _result(lam, scalar)


def _elapsed_checks(t: NDArray[np.float64]) -> list[tuple[NDArray[np.bool_], str]]:
    with np.errstate(invalid="ignore"):
        return [(~(t >= 0), "elapsed time t must be >= 0 seconds and not NaN")]


def _x(t: NDArray[np.float64], k: NDArray[np.float64], lam: NDArray[np.float64]) -> NDArray[np.float64]:
    """(t / lam) ** k, the cumulative hazard; overflows to +inf quietly (S = 0 there)."""
    with np.errstate(over="ignore"):
        return np.asarray(np.power(np.divide(t, lam), k))


def _prepare(where: str, t: ArrayLike, k: ArrayLike, lam: ArrayLike, tname: str = "t"):
    ta, ts = _to_float(tname, t)
    ka, ks = _to_float("k", k)
    la, ls = _to_float("lam", lam)
    arrs = _broadcast(where, {tname: ta, "k": ka, "lam": la})
    return arrs, ts and ks and ls


def log_survival(t: ArrayLike, k: ArrayLike, lam: ArrayLike) -> FloatOrArray:
    """log S(t) = -(t / lam) ** k for elapsed times t >= 0 (never forms S itself, so no underflow)."""
    where = "log_survival"
    arrs, scalar = _prepare(where, t, k, lam)
    check_weibull_params(arrs["k"], arrs["lam"], where)
    _raise_if_bad(where, _elapsed_checks(arrs["t"]), arrs, scalar)
    return _result(-_x(arrs["t"], arrs["k"], arrs["lam"]), scalar)


def survival(t: ArrayLike, k: ArrayLike, lam: ArrayLike) -> FloatOrArray:
    """S(t) = exp(-(t / lam) ** k) for elapsed times t >= 0."""
    where = "survival"
    arrs, scalar = _prepare(where, t, k, lam)
    check_weibull_params(arrs["k"], arrs["lam"], where)
    _raise_if_bad(where, _elapsed_checks(arrs["t"]), arrs, scalar)
    return _result(np.exp(-_x(arrs["t"], arrs["k"], arrs["lam"])), scalar)


def quantile(s: ArrayLike, k: ArrayLike, lam: ArrayLike) -> FloatOrArray:
    """Elapsed time at which S equals s: lam * (-ln s) ** (1 / k), for s in [0, 1] (s = 0 gives inf)."""
    where = "quantile"
    arrs, scalar = _prepare(where, s, k, lam, tname="s")
    check_weibull_params(arrs["k"], arrs["lam"], where)
    sa = arrs["s"]
    with np.errstate(invalid="ignore"):
        bad = ~((sa >= 0) & (sa <= 1))
    _raise_if_bad(where, [(bad, "survival level s must be in [0, 1]")], arrs, scalar)
    with np.errstate(divide="ignore", over="ignore"):
        out = np.power(-np.log(sa), 1.0 / arrs["k"]) * arrs["lam"]
    return _result(out, scalar)


@dataclass(frozen=True)
class WeibullPrior:
    """A scalar Weibull survival prior S(t) = exp(-(t / lam) ** k), t in elapsed seconds."""

    k: float
    lam: float

    def __post_init__(self) -> None:
        check_weibull_params(self.k, self.lam, "WeibullPrior")
        object.__setattr__(self, "k", float(self.k))
        object.__setattr__(self, "lam", float(self.lam))

    @classmethod
    def from_quantiles(cls, q25: float, q75: float) -> "WeibullPrior":
        k, lam = weibull_from_quantiles(float(q25), float(q75))
        return cls(k, lam)

    def survival(self, t: ArrayLike) -> FloatOrArray:
        return survival(t, self.k, self.lam)

    def log_survival(self, t: ArrayLike) -> FloatOrArray:
        return log_survival(t, self.k, self.lam)

    def quantile(self, s: ArrayLike) -> FloatOrArray:
        return quantile(s, self.k, self.lam)

    @property
    def q25(self) -> float:
        return float(quantile(0.75, self.k, self.lam))

    @property
    def q75(self) -> float:
        return float(quantile(0.25, self.k, self.lam))

    @property
    def median(self) -> float:
        return float(quantile(0.5, self.k, self.lam))
