"""mapping.times: the one parser of times (attach --times, dataset from-hloc --times, the hloc adapter's query_time)."""
from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from presist.mapping.times import TimesError, parse_time, read_times


def test_parse_time_seconds_and_iso():
    t = 1714719600.0  # 2024-05-03T07:00:00Z
    for v in (t, int(t), np.float64(t), np.array(t), "1714719600", " 1714719600.0 ", "2024-05-03T07:00:00",
              "2024-05-03T07:00:00Z", "2024-05-03T09:00:00+02:00", dt.datetime(2024, 5, 3, 7),
              dt.datetime(2024, 5, 3, 9, tzinfo=dt.timezone(dt.timedelta(hours=2)))):
        assert parse_time(v) == t, v
    assert parse_time("2024-05-03T07:00:00.250") == t + 0.25
    for bad, msg in [("2024-13-03", "neither seconds nor an ISO 8601"), ("", "neither seconds"),
                     (float("nan"), "not finite"), ("inf", "not finite"), (True, "must be seconds"),
                     (None, "must be seconds"), ([1], "must be seconds")]:
        with pytest.raises(TimesError, match=msg):
            parse_time(bad, "q.jpg")
    with pytest.raises(ValueError, match="^q.jpg: "):  # TimesError is a ValueError naming the value
        parse_time("soon", "q.jpg")


def test_read_times_csv_and_jsonl(tmp_path):
    csv = tmp_path / "t.csv"
    csv.write_text("name, time\nq/a.jpg, 2024-05-03T07:00:00\nq/b.jpg,12.5\n")
    assert read_times(csv) == {"q/a.jpg": 1714719600.0, "q/b.jpg": 12.5}
    js = tmp_path / "t.jsonl"
    js.write_text('{"name": "a.jpg", "time": "2024-05-03T07:00:00Z"}\n{"name": "b.jpg", "time": 3}\n')
    assert read_times(js) == {"a.jpg": 1714719600.0, "b.jpg": 3.0}
    js.write_text('{"name": "a.jpg", "time": 1}\n{"name": "a.jpg", "time": 2}\n')
    with pytest.raises(TimesError, match=r"t\.jsonl:2: name 'a.jpg' listed twice"):
        read_times(js)
    js.write_text('{"image": "a.jpg", "time": 1}\n')
    with pytest.raises(TimesError, match=r't\.jsonl:1: expected \{"name"'):
        read_times(js)
    csv.write_text("name,time\na.jpg,\n")
    with pytest.raises(TimesError, match=r"t\.csv:2: time '' is neither"):
        read_times(csv)
    with pytest.raises(TimesError, match="no such times file"):
        read_times(tmp_path / "nope.csv")
