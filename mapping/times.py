"""Times as users give them: seconds or ISO 8601 date-times, one value or a times file.

One home for what ``presist attach --times``, ``presist dataset from-hloc --times`` and the hloc
adapter's ``query_time`` accept:

* a number of seconds (int, float, numpy scalar, or a string such as ``"1714521610.5"``);
* an ISO 8601 date-time string (``2024-05-03T07:00:00``, ``...Z``, ``...+02:00``) or a
  :class:`datetime.datetime`: seconds since 1970-01-01 UTC; without a zone it is read as UTC.

Images without a time in a file may carry one in EXIF (:func:`exif_time`).

A times file is CSV (a header with columns ``name`` and ``time``) or JSONL (``{"name", "time"}``
per line, by suffix ``.jsonl`` / ``.json``); each name once.
"""
from __future__ import annotations

import csv
import datetime as dt
import math
import os
from pathlib import Path
from typing import Any

from presist.persistence.jsonl import read_jsonl_objects


class TimesError(ValueError):
    pass


def parse_time(value: Any, where: str = "time") -> float:
    """Seconds from seconds or an ISO 8601 date-time (no zone: UTC); ``where`` names the value in errors."""
    if isinstance(value, dt.datetime):
        d = value if value.tzinfo is not None else value.replace(tzinfo=dt.timezone.utc)
        return d.timestamp()
    if isinstance(value, bool):
        raise TimesError(f"{where}: time must be seconds or an ISO 8601 string, got {value!r}")
    if isinstance(value, str):
        s = value.strip()
        try:
            value = float(s)
        except ValueError:
            try:
                d = dt.datetime.fromisoformat(s.replace("Z", "+00:00"))
            except ValueError:
                raise TimesError(f"{where}: time {value!r} is neither seconds nor an ISO 8601 date-time "
                                 "(e.g. 2024-05-01T09:30:00)") from None
            return parse_time(d, where)
    try:
        t = float(value)  # int, float, numpy scalars and 0-d arrays
    except (TypeError, ValueError):
        raise TimesError(f"{where}: time must be seconds or an ISO 8601 string, got {value!r}") from None
    if not math.isfinite(t):
        raise TimesError(f"{where}: time is not finite ({value!r})")
    return t


def read_times(path: str | os.PathLike) -> dict[str, float]:
    """name -> seconds from a CSV (header ``name,time``) or JSONL (``{"name", "time"}``) file."""
    p = Path(path)
    if not p.is_file():
        raise TimesError(f"{p}: no such times file")
    out: dict[str, float] = {}
    if p.suffix.lower() in (".jsonl", ".json"):
        problems: list[str] = []
        rows = read_jsonl_objects(p, str(p), problems)
        if problems:
            raise TimesError("; ".join(problems))
        for i, row in rows:
            if not isinstance(row.get("name"), str) or "time" not in row:
                raise TimesError(f'{p}:{i}: expected {{"name": "<image>", "time": <seconds or ISO date>}}')
            if row["name"] in out:
                raise TimesError(f"{p}:{i}: name {row['name']!r} listed twice")
            out[row["name"]] = parse_time(row["time"], f"{p}:{i}")
        return out
    reader = csv.DictReader(p.read_text().splitlines())
    if reader.fieldnames is None or not {"name", "time"} <= {f.strip() for f in reader.fieldnames}:
        raise TimesError(f"{p}:1: a CSV times file needs a header with columns 'name' and 'time', "
                         f"got {reader.fieldnames}")
    for i, row in enumerate(reader, 2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        if not row.get("name"):
            raise TimesError(f"{p}:{i}: name: empty")
        if row["name"] in out:
            raise TimesError(f"{p}:{i}: name {row['name']!r} listed twice")
        out[row["name"]] = parse_time(row.get("time", ""), f"{p}:{i}")
    return out


def exif_time(path: str | os.PathLike) -> float | None:
    """EXIF DateTimeOriginal as seconds (wall clock read as UTC, or with OffsetTimeOriginal), or None."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            ifd = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD holds DateTimeOriginal
    except Exception:
        return None
    raw = ifd.get(36867)
    if not isinstance(raw, str):
        return None
    try:
        d = dt.datetime.strptime(raw.strip().rstrip("\x00"), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    tz = dt.timezone.utc
    off = ifd.get(36881)  # OffsetTimeOriginal, e.g. "+02:00"
    if isinstance(off, str) and len(off.strip()) >= 6:
        try:
            sign = -1 if off.strip()[0] == "-" else 1
            hh, mm = off.strip()[1:].split(":")[:2]
            tz = dt.timezone(sign * dt.timedelta(hours=int(hh), minutes=int(mm)))
        except ValueError:
            pass
    return d.replace(tzinfo=tz).timestamp()
