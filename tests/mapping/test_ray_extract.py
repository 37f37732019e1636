"""``presist map --ray``: the SIFT as Ray tasks on a real local cluster (one per session) gives the
serial run's COLMAP database, row for row, and so the same map; a worker killed mid-task is rerun
and no image reaches the database twice."""
from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from tests.ray_session import Killer, ray_cluster


@pytest.fixture(scope="session")
def ray_local():
    return ray_cluster()


def _dump(db):
    con = sqlite3.connect(db)
    try:
        return {t: sorted(con.execute(f"SELECT * FROM {t}").fetchall(), key=repr)
                for (t,) in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        con.close()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from tests.tiny_map import tiny_map

    ds_dir, priors, mapdir = tiny_map(tmp_path_factory)
    return tmp_path_factory.mktemp("ray_extract"), ds_dir, priors, mapdir


def test_ray_extraction_gives_the_serial_database_and_map(ray_local, store):
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc import cli

    root, ds_dir, priors, mapdir = store
    out = root / "map"
    assert cli.main(["map", str(ds_dir), "--priors", str(priors), "--out", str(out), "--ray", "local"]) == 0
    serial_db, ray_db = mapdir.parent / f"{mapdir.name}.work" / "database.db", root / "map.work" / "database.db"
    a, b = _dump(serial_db), _dump(ray_db)
    for t in ("cameras", "images", "frames", "frame_data", "rigs", "keypoints", "descriptors"):
        assert a[t] == b[t], f"table {t} differs"
    assert len(b["images"]) == len(load(ds_dir).by_role("map"))
    m0, m1 = PersistentMap.load(mapdir), PersistentMap.load(out)
    np.testing.assert_array_equal(m0.point_ids, m1.point_ids)
    np.testing.assert_array_equal(m0.xyz, m1.xyz)


def test_ray_extraction_worker_killed_mid_task(ray_local, store):
    from presist.mapping.dataset import load
    from presist.mapping.sfm import SfMConfig, extract

    root, ds_dir, _, mapdir = store
    ds = load(ds_dir)
    ims = ds.by_role("map")
    work = root / "killed.work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    killer = Killer("extract_chunk", lambda: True)  # the first SIFT task seen, mid-task
    killer.start()
    try:
        extract(ds, ims, work, SfMConfig(), [], ray="local")
    finally:
        killer.stop.set()
        killer.join()
    assert killer.killed is not None, "no SIFT task was found to kill"
    a, b = _dump(mapdir.parent / f"{mapdir.name}.work" / "database.db"), _dump(work / "database.db")
    for t in ("cameras", "images", "keypoints", "descriptors"):
        assert a[t] == b[t], f"table {t} differs"
