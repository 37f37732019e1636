"""``presist localize --ray``: on a real local Ray cluster (one per session), the map shipped once
through the object store, queries sharded over actors: the serial run's lines (timings aside),
resumed, and a worker killed mid-job (SIGKILL, Ray retries) loses no query and writes none twice."""
from __future__ import annotations

import json

import pytest

from tests.ray_session import Killer, ray_cluster

TIMING = ("time_s", "time_match_s", "time_prune_s", "time_ransac_s", "time_features_s", "map_load", "config_id")


@pytest.fixture(scope="session")
def ray_local():
    return ray_cluster()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.tiny_map import tiny_map

    ds_dir, _, map_dir = tiny_map(tmp_path_factory)
    import shutil

    root = tmp_path_factory.mktemp("ray_localize")
    shutil.copytree(map_dir, root / "map")  # its own copy: the driver writes the search graph into it
    return root, ds_dir, root / "map"


def _strip(rows, drop=()):
    out = {}
    for r in rows:
        r = {k: v for k, v in r.items() if k not in TIMING and k not in drop}
        r["match_info"] = {k: v for k, v in r["match_info"].items() if not k.startswith("time_")}
        out[r["image"]] = r
    return out


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def serial(tiny):
    from presist.reloc.localize_cli import main

    root, ds, mapdir = tiny
    out = root / "serial.jsonl"
    assert main([str(mapdir), str(ds), "--out", str(out), "--departed", "--feature-cache", str(root / "f")]) == 0
    return _lines(out)


def test_ray_rows_equal_serial_and_resume(ray_local, tiny, serial):
    from presist.reloc.localize_cli import main

    root, ds, mapdir = tiny
    out = root / "ray.jsonl"
    assert main([str(mapdir), str(ds), "--out", str(out), "--departed", "--feature-cache", str(root / "f"),
                 "--ray", "local", "--ray-workers", "2", "--ray-shard", "2"]) == 0
    got = _lines(out)
    assert sorted(r["image"] for r in got) == sorted(r["image"] for r in serial)
    assert _strip(got) == _strip(serial)
    assert all(r["config_id"] == serial[0]["config_id"] for r in got)  # the same configuration: resumable
    # Resume: drop two lines; the rerun localizes only those.
    keep = got[:-2]
    out.write_text("".join(json.dumps(r) + "\n" for r in keep))
    assert main([str(mapdir), str(ds), "--out", str(out), "--departed", "--feature-cache", str(root / "f"),
                 "--ray", "local", "--ray-workers", "1"]) == 0
    again = _lines(out)
    assert [r["image"] for r in again[:-2]] == [r["image"] for r in keep]
    # run_query counts the queries of each run (a resumed serial run restarts it too)
    assert _strip(again, ["run_query"]) == _strip(serial, ["run_query"])


def test_ray_localize_worker_killed_mid_job(ray_local, tiny, serial):
    from presist.reloc.ray_localize import localize_to_file_ray

    root, ds, mapdir = tiny
    out = root / "killed.jsonl"
    n = len(serial)
    done = []

    def some_done():
        # The writer flushes every few lines: watch the driver's own count instead of the file.
        return len(done) if 0 < len(done) < n else None

    import presist.reloc.ray_localize as rl

    orig = rl.run_shards

    def counting(actors, shards, on_rows):
        def wrapped(rows):
            on_rows(rows)
            done.extend(r["image"] for r in rows)
        return orig(actors, shards, wrapped)

    rl.run_shards = counting
    killer = Killer("LocalizeActor", some_done)
    killer.start()
    try:
        rows = localize_to_file_ray(mapdir, ds, out, "local", {"departed": True}, workers=2, shard_size=1,
                                    feature_cache=root / "f")
    finally:
        rl.run_shards = orig
        killer.stop.set()
        killer.join()
    assert killer.killed is not None, "no LocalizeActor worker was found to kill while the job ran"
    lines = _lines(out)
    assert len(lines) == n and len({r["image"] for r in lines}) == n  # none lost, none twice
    assert _strip(rows) == _strip(serial)


def test_ray_actor_leaves_no_map_copy_behind(ray_local, tiny, serial):
    """Ray kills actors (no atexit), so an actor removes its unpacked copy of the map itself, once
    loaded; its queries still run from what it loaded (the graph's memory map outlives the file)."""
    import os

    import ray

    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.ray_localize import map_blob, start_actors

    root, ds_dir, mapdir = tiny
    conf = LocalizeConfig.from_dict({"departed": True})
    blob = map_blob(PersistentMap.load(mapdir), conf)
    (actor,) = start_actors(ray.put(blob), load(ds_dir), conf, 1, 1, root / "f")
    try:
        info = ray.get(actor.info.remote())
        assert info["unpacked_to"] and not os.path.exists(info["unpacked_to"])
        assert info["index"]["source"] == "file"  # the saved graph, not a rebuild
        first = serial[0]["image"]
        (row,) = ray.get(actor.localize.remote([(0, first)]))
        got, want = _strip([row], ["run_query"])[first], _strip(serial[:1], ["run_query"])[first]
        assert got == {k: want[k] for k in got}  # the map's own fields are the driver's to add
    finally:
        ray.kill(actor)
