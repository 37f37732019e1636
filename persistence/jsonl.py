"""Reading JSON Lines files with every bad line reported: the one home of the per-line checks.

Used by the dataset loader (``images.jsonl``, ``tracks.jsonl``) and the priors file reader, so
that a broken line reads the same everywhere: ``WHERE:LINE: json: problem (fix)``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def read_jsonl_objects(path: str | os.PathLike[str], where: str, problems: list[str]) -> list[tuple[int, dict[str, Any]]]:
    """(line number, object) for every non-blank line of ``path`` that is a JSON object.

    A line that is not valid JSON, or not an object, is skipped and appends one message
    ``{where}:{line}: json: ...`` to ``problems`` (collect them all, then raise once).
    """
    rows: list[tuple[int, dict[str, Any]]] = []
    with open(path, encoding="utf-8") as f:
        for lineno, raw in enumerate(f, start=1):
            text = raw.strip()
            if not text:
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as exc:
                problems.append(f"{where}:{lineno}: json: invalid JSON at column {exc.colno}: {exc.msg} "
                                "(write one JSON object per line)")
                continue
            if not isinstance(obj, dict):
                problems.append(f"{where}:{lineno}: json: expected a JSON object, got {type(obj).__name__} "
                                "(write one object per line)")
                continue
            rows.append((lineno, obj))
    return rows


def read_append_log(path: str | os.PathLike[str], error: type[Exception]) -> tuple[list[tuple[int, Any]], int | None]:
    """(line number, JSON value) of every complete, non-blank line of an append-only log, and the
    byte offset of a torn last line (no newline: its writer was killed inside it), else None.

    The logs that use it (evidence, ExMaps' live model) write each record with one write ending in
    a newline, so a kill leaves only the last line incomplete; a complete line that is not JSON is
    corruption, not an interrupted run, and raises ``error`` naming the line."""
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")
    out: list[tuple[int, Any]] = []
    torn_at, offset = None, 0
    for i, raw in enumerate(lines):
        start, offset = offset, offset + len(raw) + 1
        if i == len(lines) - 1:
            if raw.strip():
                torn_at = start
            break
        if not raw.strip():
            continue
        try:
            out.append((i + 1, json.loads(raw)))
        except json.JSONDecodeError as e:
            raise error(f"{path}:{i + 1}: not valid JSON ({e.msg}); the log is corrupt (delete the line and "
                        "everything after it to redo those queries)") from None
    return out, torn_at


def read_headed_log(path: str | os.PathLike[str], error: type[Exception], *, fmt: str, versions: tuple[int, ...],
                    kind: str, required: tuple[str, ...], what: str, record: str,
                    hint: str = "") -> tuple[dict[str, Any] | None, list[tuple[int, dict[str, Any]]], int | None]:
    """(header, (line number, record) of every record, torn offset) of a log whose first line is
    ``{"format": fmt, "version": V}`` (V in ``versions``) and whose other lines are
    ``{"kind": kind, ...}`` records holding every field in ``required``; anything else raises
    ``error`` naming the file and line. ``what`` names the log and ``record`` its records in those
    messages (e.g. "evidence log", "a query record"); ``hint`` follows a wrong header."""
    p = Path(path)
    lines, torn_at = read_append_log(p, error)
    header: dict[str, Any] | None = None
    records: list[tuple[int, dict[str, Any]]] = []
    for lineno, doc in lines:
        if header is None:
            if not (isinstance(doc, dict) and doc.get("format") == fmt):
                raise error(f"{p}:1: not a presist {what} (no header with format {fmt!r}){hint}")
            if doc.get("version") not in versions:
                raise error(f"{p}:1: {what} version {doc.get('version')!r}, this code reads "
                            f"{versions if len(versions) > 1 else versions[0]}")
            header = doc
            continue
        if not (isinstance(doc, dict) and doc.get("kind") == kind):
            raise error(f"{p}:{lineno}: expected {record} ({{\"kind\": \"{kind}\", ...}})")
        for key in required:
            if key not in doc:
                raise error(f"{p}:{lineno}: {record.split(' ', 1)[1]} without field {key!r}")
        records.append((lineno, doc))
    return header, records, torn_at
