"""The append-only log readers of persistence/jsonl.py, which the evidence log and ExMaps' live
model both read through."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from presist.persistence.jsonl import read_append_log, read_headed_log


class LogError(ValueError):
    pass


def _write(path: Path, *docs: object, tail: str = "") -> Path:
    path.write_text("".join(json.dumps(d) + "\n" for d in docs) + tail)
    return path


KW = dict(fmt="test.log", versions=(1, 2), kind="rec", required=("a",), what="test log", record="a test record")


def test_torn_last_line_is_reported_not_returned(tmp_path: Path) -> None:
    p = _write(tmp_path / "l.jsonl", {"x": 1}, {"x": 2}, tail='{"x": 3')
    lines, torn = read_append_log(p, LogError)
    assert [d["x"] for _, d in lines] == [1, 2]
    assert torn == len(p.read_bytes()) - len('{"x": 3')


def test_corrupt_complete_line_names_the_line(tmp_path: Path) -> None:
    p = tmp_path / "l.jsonl"
    p.write_text('{"x": 1}\nnot json\n{"x": 2}\n')
    with pytest.raises(LogError, match=r"l\.jsonl:2: not valid JSON"):
        read_append_log(p, LogError)


def test_headed_log_returns_header_records_and_line_numbers(tmp_path: Path) -> None:
    p = _write(tmp_path / "l.jsonl", {"format": "test.log", "version": 2}, {"kind": "rec", "a": 5},
               tail="\n" + json.dumps({"kind": "rec", "a": 6}) + "\n")
    header, records, torn = read_headed_log(p, LogError, **KW)
    assert header == {"format": "test.log", "version": 2} and torn is None
    assert [(n, d["a"]) for n, d in records] == [(2, 5), (4, 6)]  # the blank line 3 is skipped, numbers kept


@pytest.mark.parametrize(("docs", "message"), [
    ([{"format": "other"}], r":1: not a presist test log \(no header with format 'test.log'\); start anew"),
    ([{"format": "test.log", "version": 9}], r":1: test log version 9, this code reads \(1, 2\)"),
    ([{"format": "test.log", "version": 1}, {"kind": "other"}], r':2: expected a test record \(\{"kind": "rec"'),
    ([{"format": "test.log", "version": 1}, {"kind": "rec"}], r":2: test record without field 'a'"),
])
def test_headed_log_errors_name_file_line_and_field(tmp_path: Path, docs: list[object], message: str) -> None:
    p = _write(tmp_path / "l.jsonl", *docs)
    with pytest.raises(LogError, match=message):
        read_headed_log(p, LogError, **KW, hint="; start anew")
