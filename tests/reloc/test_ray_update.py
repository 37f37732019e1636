"""``presist localize --update --ray``: the windowed evidence rule on a real local Ray cluster (one
per session). A window shorter than the gap between queries is the serial loop exactly; any window
gives the same log and lines whatever the workers and shards; a worker killed mid-job (SIGKILL,
Ray retries) counts no record twice and loses none."""
from __future__ import annotations

import json
import shutil

import pytest

from tests.ray_session import Killer, ray_cluster

TIMING = ("time_s", "time_match_s", "time_prune_s", "time_ransac_s", "time_features_s", "time_evidence_s",
          "map_load", "config_id", "method", "run_query")


@pytest.fixture(scope="session")
def ray_local():
    return ray_cluster()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.tiny_map import tiny_map

    ds_dir, _, map_dir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("ray_update")
    shutil.copytree(map_dir, root / "map")
    return root, ds_dir, root / "map"


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _rows(path):
    out = {}
    for r in _lines(path):
        r = {k: v for k, v in r.items() if k not in TIMING}
        r["match_info"] = {k: v for k, v in r["match_info"].items() if not k.startswith("time_")}
        out[r["image"]] = r
    return out


def _records(path):
    # "row": the serial loop's record also carries its results line (its durable unit); the Ray
    # windows write lines after the window's records, so their records have none
    return [{k: v for k, v in r.items() if k not in ("_line", "row")} for r in _lines(path)[1:]]


def _run(tiny, name, *extra):
    from presist.reloc.localize_cli import main

    root, ds, mapdir = tiny
    out, log = root / f"{name}.jsonl", root / f"{name}.evidence.jsonl"
    assert main([str(mapdir), str(ds), "--out", str(out), "--update", "--evidence", str(log),
                 "--feature-cache", str(root / "f"), *extra]) == 0
    return out, log


@pytest.fixture(scope="module")
def serial(tiny):
    return _run(tiny, "serial")


def test_a_window_below_the_query_gap_is_the_serial_loop(ray_local, tiny, serial):
    from presist.mapping.dataset import load

    times = sorted(im.time for im in load(tiny[1]).by_role("query"))
    gap = min(b - a for a, b in zip(times, times[1:]) if b > a)
    out, log = _run(tiny, "w_small", "--ray", "local", "--ray-workers", "2", "--ray-window", str(gap / 2))
    assert _records(log) == _records(serial[1])
    assert _rows(out) == _rows(serial[0])
    assert all(r["method"].endswith(f"@window{gap / 2:g}s") for r in _lines(out))


def test_windows_are_deterministic_and_survive_a_killed_worker(ray_local, tiny):
    from presist.reloc.evidence.log import read_log

    a_out, a_log = _run(tiny, "w_day_a", "--ray", "local", "--ray-workers", "1", "--ray-window", "86400")
    recs = _records(a_log)
    assert len({r["image"] for r in recs}) == len(recs) == len(_lines(a_out))
    # Another worker count and shard size, killed mid-job: the same log and lines.
    root = tiny[0]
    b_log = root / "w_day_b.evidence.jsonl"
    killer = Killer("UpdateActor", lambda: True)
    killer.start()
    try:
        b_out, b_log = _run(tiny, "w_day_b", "--ray", "local", "--ray-workers", "2", "--ray-shard", "1",
                            "--ray-window", "86400")
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None, "no UpdateActor worker was found to kill while the job ran"
    assert _records(b_log) == recs
    assert _rows(b_out) == _rows(a_out)
    assert read_log(b_log).torn_at is None
    # Resume: drop the last two lines and the last record; the rerun counts each record once.
    lines = b_log.read_text().splitlines(keepends=True)
    b_log.write_text("".join(lines[:-1]))
    rows = b_out.read_text().splitlines(keepends=True)
    b_out.write_text("".join(rows[:-2]))
    _run(tiny, "w_day_b", "--ray", "local", "--ray-window", "86400")
    assert _records(b_log) == recs
    assert _rows(b_out) == _rows(a_out)
