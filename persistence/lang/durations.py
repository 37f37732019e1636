"""Durations as a VLM writes them → float seconds, and back to short human text.

Accepted: a number of seconds (``3600``, ``"3600"``, ``1.5e3``) or a string with units
(``"45 s"``, ``"10 min"``, ``"2.5 hours"``, ``"3 days"``, ``"2 weeks"``, ``"6 months"``,
``"1 year"``), compounds (``"1 h 30 min"``, ``"1h30m"``, ``"2 days and 4 hours"``), ``"an hour"``,
and a leading hedge (``"about 10 min"``, ``"~2 h"``). ``m`` means minutes; months are ``mo``/``month``.
Ranges (``"10-20 min"``) and open-ended answers (``"forever"``) are rejected with a reason that
can be shown to the model in a repair message.
"""
from __future__ import annotations

import math
import re

__all__ = ["DurationError", "UNIT_SECONDS", "format_duration", "parse_duration"]

MINUTE = 60.0
HOUR = 3600.0
DAY = 86400.0
WEEK = 7 * DAY
YEAR = 365.25 * DAY
MONTH = YEAR / 12

UNIT_SECONDS: dict[str, float] = {}
for _names, _s in (
    (("ms", "msec", "millisecond", "milliseconds"), 1e-3),
    (("s", "sec", "secs", "second", "seconds"), 1.0),
    (("m", "min", "mins", "minute", "minutes"), MINUTE),
    (("h", "hr", "hrs", "hour", "hours"), HOUR),
    (("d", "day", "days"), DAY),
    (("w", "wk", "wks", "week", "weeks"), WEEK),
    (("mo", "mon", "month", "months"), MONTH),
    (("y", "yr", "yrs", "year", "years"), YEAR),
):
    for _n in _names:
        UNIT_SECONDS[_n] = _s

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?|an?|one"
_UNIT = "|".join(sorted((re.escape(u) for u in UNIT_SECONDS), key=len, reverse=True))
# A unit must not run on into letters ("5 mindful" is not 5 min); "1h30m" still splits.
_TERM = re.compile(rf"\s*({_NUMBER})\s*({_UNIT})(?![a-z])\s*(?:,|and|\+)?", re.IGNORECASE)
_HEDGE = re.compile(
    r"^(?:about|around|approximately|approx\.?|roughly|circa|ca\.?|~|≈|at least|at most|up to|"
    r"maybe|perhaps|some)\s*",
    re.IGNORECASE,
)
_OPEN_ENDED = re.compile(
    r"\b(?:forever|indefinite(?:ly)?|permanent(?:ly)?|never|infinite|infinity|inf|unknown|n/?a|none)\b",
    re.IGNORECASE,
)
_RANGE = re.compile(r"\d\s*(?:-|–|to)\s*\d", re.IGNORECASE)

_HINT = (
    "expected a number of seconds or a number with a unit (s, min, hours, days, weeks, months, "
    "years), e.g. 600 or \"10 min\""
)


class DurationError(ValueError):
    """A value could not be read as a duration; the message says why and what is accepted."""


def _number(token: str) -> float:
    low = token.lower()
    if low in ("a", "an", "one"):
        return 1.0
    return float(low)


def parse_duration(value: object) -> float:
    """Seconds in ``value`` (a number or a string, see the module doc); raises DurationError."""
    if isinstance(value, bool):
        raise DurationError(f"{value!r} is not a duration: {_HINT}")
    if isinstance(value, (int, float)):
        v = float(value)
        if not math.isfinite(v):
            raise DurationError(f"{value!r} is not a finite duration: give a long finite one such as \"10 years\"")
        return v
    if not isinstance(value, str):
        raise DurationError(f"{value!r} ({type(value).__name__}) is not a duration: {_HINT}")
    text = value.strip().strip(".").strip()
    if not text:
        raise DurationError(f"empty string is not a duration: {_HINT}")
    if _OPEN_ENDED.search(text):
        raise DurationError(
            f"{value!r} is open-ended: give a finite duration (a long one such as \"10 years\" "
            "for things that practically never move)"
        )
    prev = None
    while prev != text:  # "about ~10 min"
        prev = text
        text = _HEDGE.sub("", text).strip()
    # Thousands separators: "1,200 s" (a comma followed by exactly three digits).
    text = re.sub(r"(?<=\d),(?=\d{3}(?!\d))", "", text)
    try:
        return float(text)
    except ValueError:
        pass
    if _RANGE.search(text):
        raise DurationError(f"{value!r} is a range: give a single duration such as \"15 min\"")
    total = 0.0
    pos = 0
    n_terms = 0
    while pos < len(text):
        m = _TERM.match(text, pos)
        if m is None:
            break
        total += _number(m.group(1)) * UNIT_SECONDS[m.group(2).lower()]
        pos = m.end()
        n_terms += 1
    if n_terms == 0 or text[pos:].strip():
        raise DurationError(f"cannot read {value!r} as a duration: {_HINT}")
    if not math.isfinite(total):
        raise DurationError(f"{value!r} is not a finite duration")
    return total


_FORMAT_UNITS: tuple[tuple[float, str, str], ...] = (
    (YEAR, "year", "years"),
    (MONTH, "month", "months"),
    (WEEK, "week", "weeks"),
    (DAY, "day", "days"),
    (HOUR, "hour", "hours"),
    (MINUTE, "min", "min"),
    (1.0, "s", "s"),
)


def format_duration(seconds: float) -> str:
    """Short text for ``seconds`` that :func:`parse_duration` reads back exactly when it is a whole
    or half number of some unit ("1 week", "6 hours", "90 s"), else to 3 significant digits."""
    s = float(seconds)
    if not math.isfinite(s):
        raise ValueError(f"format_duration: {seconds!r} is not finite")
    if s <= 0:
        return f"{s:g} s"
    for unit, one, many in _FORMAT_UNITS:
        v = s / unit
        if v >= 1 and abs(v * 2 - round(v * 2)) < 1e-9 * max(1.0, v):
            return f"{v:g} {one if v == 1 else many}"
    for unit, one, many in _FORMAT_UNITS:
        v = s / unit
        if v >= 1 or unit == 1.0:
            return f"{v:.3g} {one if v == 1 else many}"
    raise AssertionError("unreachable")
