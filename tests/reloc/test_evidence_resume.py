"""`presist localize --update` killed (SIGKILL, real processes) at named points and at a random
moment, then rerun: results rows (minus timings) and the map `presist update` bakes are identical
to an uninterrupted run's; a second writer on the same log is refused, naming the holder."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.tiny_map import tiny_map

ENV = {**os.environ, "HF_HUB_OFFLINE": "1"}
RUN_FIELDS = ("run_query", "map_load")


def _presist(*args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "presist", *args], capture_output=True, text=True, timeout=timeout,
                          env={**ENV, **(env or {})}, check=False)


def _localize(mapdir: Path, ds: Path, out: Path, log: Path, cache: Path, env: dict | None = None):
    return _presist("localize", str(mapdir), str(ds), "--out", str(out), "--update", "--evidence", str(log),
                    "--feature-cache", str(cache), env=env)


def _rows(path: Path) -> list[dict]:
    """results.jsonl rows without their timings and what describes the run rather than the query
    (its position in the run, the map's load cost on a run's first query): all else must match to
    the bit."""
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    return sorted(({k: v for k, v in r.items() if not k.startswith("time_") and k not in RUN_FIELDS} for r in rows),
                  key=lambda r: (r["time"], r["image"]))


def _baked(mapdir: Path, log: Path, out: Path) -> dict[str, np.ndarray]:
    r = _presist("update", str(mapdir), "--evidence", str(log), "--out", str(out))
    assert r.returncode == 0, r.stderr
    with np.load(out / "persistence.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The tiny map and an uninterrupted run: its rows, its baked filters, its duration."""
    ds, _, mapdir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("resume")
    cache = root / "features"
    t0 = time.monotonic()
    r = _localize(mapdir, ds, root / "ref.jsonl", root / "ref_ev.jsonl", cache)
    assert r.returncode == 0, r.stderr
    seconds = time.monotonic() - t0
    n = len((root / "ref.jsonl").read_text().splitlines())
    assert n >= 5
    return ds, mapdir, root, cache, _rows(root / "ref.jsonl"), _baked(mapdir, root / "ref_ev.jsonl", root / "ref_map"), seconds


def _check_same(ref, out: Path, log: Path, name: str) -> None:
    ds, mapdir, root, cache, rows, baked, _ = ref
    assert _rows(out) == rows
    got = _baked(mapdir, log, root / f"{name}_map")
    assert set(got) == set(baked)
    for k, v in baked.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    # one record per query, in time order, each with its row
    recs = [json.loads(x) for x in log.read_text().splitlines()[1:]]
    assert [r["image"] for r in recs] == [r["image"] for r in rows] and all("row" in r for r in recs)


@pytest.mark.parametrize("kills", [
    ["evidence:before_record:2"],  # evidence in the filters, no record: the query is redone
    ["evidence:mid_record:3"],  # a torn record: dropped, the query is redone
    ["evidence:after_record:2"],  # record on disk, row not in results.jsonl: restored, not redone
    ["evidence:after_record:5", "evidence:mid_record:1"],  # killed twice, the second time while resuming
])
def test_a_kill_at_a_named_point_then_a_rerun_gives_the_uninterrupted_run(ref, kills):
    ds, mapdir, root, cache, rows, baked, _ = ref
    name = "_".join(k.replace(":", "-") for k in kills)
    out, log = root / f"{name}.jsonl", root / f"{name}_ev.jsonl"
    for k in kills:
        r = _localize(mapdir, ds, out, log, cache, env={"PRESIST_KILL_AT": k})
        assert r.returncode == -signal.SIGKILL, (k, r.returncode, r.stderr[-2000:])
    done_before = len(log.read_text().splitlines()) - 1  # records on disk (a torn one counts, and is dropped)
    r = _localize(mapdir, ds, out, log, cache)
    assert r.returncode == 0, r.stderr
    _check_same(ref, out, log, name)
    if "after_record" in kills[-1]:
        # The logged query whose row was lost is restored from its record, not localized again
        # (localizing it now would prune it with its own evidence).
        assert "restored from it" in r.stderr
        assert f"{done_before} queries already in it" in r.stderr


def test_a_kill_at_a_random_moment_then_a_rerun_gives_the_uninterrupted_run(ref):
    ds, mapdir, root, cache, rows, baked, seconds = ref
    rng = np.random.default_rng(25)
    out, log = root / "random.jsonl", root / "random_ev.jsonl"
    for i in range(2):
        p = subprocess.Popen([sys.executable, "-m", "presist", "localize", str(mapdir), str(ds), "--out", str(out),
                              "--update", "--evidence", str(log), "--feature-cache", str(cache)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        time.sleep(float(rng.uniform(0.3, 1.0)) * seconds)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    r = _localize(mapdir, ds, out, log, cache)
    assert r.returncode == 0, r.stderr
    _check_same(ref, out, log, "random")


def test_a_second_writer_on_the_same_log_is_refused_naming_the_holder(ref, tmp_path):
    ds, mapdir, root, cache, rows, baked, _ = ref
    out, log, go = tmp_path / "a.jsonl", tmp_path / "ev.jsonl", tmp_path / "go"
    first = subprocess.Popen([sys.executable, "-m", "presist", "localize", str(mapdir), str(ds), "--out", str(out),
                              "--update", "--evidence", str(log), "--feature-cache", str(cache)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**ENV, "PRESIST_PAUSE_AT": "evidence:locked", "PRESIST_PAUSE_FILE": str(go)})
    try:
        deadline = time.monotonic() + 120
        while not Path(str(go) + ".reached").exists():
            assert first.poll() is None and time.monotonic() < deadline, "the first writer never took its lock"
            time.sleep(0.05)
        second = _localize(mapdir, ds, tmp_path / "b.jsonl", log, cache)
        assert second.returncode == 2
        err = second.stderr
        assert "being written by" in err and f"pid {first.pid}" in err and "localize" in err and "wait" in err
        assert not (tmp_path / "b.jsonl").exists()  # refused before anything was written
    finally:
        go.write_text("")
        _, err1 = first.communicate(timeout=300)
    assert first.returncode == 0, err1
    # The first run's log is whole; once it is done, the same command resumes (nothing twice).
    size = log.stat().st_size
    again = _localize(mapdir, ds, out, log, cache)
    assert again.returncode == 0 and log.stat().st_size == size
    assert _rows(out) == rows
