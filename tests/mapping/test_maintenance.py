"""Long-term maintenance: the long store, ``presist extend`` (old ids kept, new points with priors,
the session's evidence in the old filters, MAPDIR untouched, bad input refused, a SIGKILL resumed)
and ``presist compact`` (archive, --restore), on the long-tiny store (3 days, 8 map images a day)."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from presist.mapping import PersistentMap
from presist.mapping import dataset as D
from presist.mapping.build import build_map
from presist.mapping.compact import CompactError
from presist.mapping.extend import ExtendError
from presist.mapping.sfm import quiet_colmap
from presist.mapping.synth import generate, plan
from presist.mapping.synth.events import DAY, HOUR

ROOT = Path(__file__).resolve().parents[2]
# Known poses: the tests are about extend and compact, not about SfM of eight 320x240 frames.
MAP_CONF = {"sfm": {"seed": 0, "poses": "known"}}


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def long_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(dataset, oracle priors of every image, day-0 map) of the long-tiny store over 3 days."""
    from presist.reloc import cli

    quiet_colmap(False)
    root = tmp_path_factory.mktemp("long")
    ds, priors, day0 = root / "dataset", root / "priors.jsonl", root / "day0"
    generate(ds, preset="long-tiny", seed=0)
    assert cli.main(["priors", "oracle", str(ds), "--out", str(priors)]) == 0
    build_map(ds, day0, priors, MAP_CONF, log=lambda s: None, sessions=["day0_map"])
    return ds, priors, day0


@pytest.fixture(scope="module")
def extended(long_store: tuple[Path, Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    ds, priors, day0 = long_store
    out = tmp_path_factory.mktemp("ext") / "day1"
    PersistentMap.load(day0).extend(ds, "day1_map", out, priors=priors, log=lambda s: None)
    return out


# ----------------------------------------------------------------------------- the long store


def test_long_store_has_a_walk_and_queries_every_day(long_store: tuple[Path, Path, Path]) -> None:
    from presist.mapping.odometry import read_odometry

    ds = D.load(long_store[0])
    assert ds.meta["days"] == 3
    walks = [s for s in ds.sessions if s.endswith("_map")]
    assert walks == ["day0_map", "day1_map", "day2_map"]
    for d in range(3):
        walk = [im for im in ds.images if im.session == f"day{d}_map"]
        assert len(walk) == 8 and all(im.role == "map" for im in walk)
        assert min(im.time for im in walk) == d * DAY  # 10:00 of day d
        q = [im for im in ds.images if im.session == f"day{d}_pm"]
        assert len(q) == 3 and all(im.role == "query" and im.time >= d * DAY + 7 * HOUR for im in q)
    odo = read_odometry(ds.root)
    assert odo is not None and sorted(odo) == sorted(im.name for im in ds.by_role("map"))


def test_days_reshape_the_rendered_presets_and_leave_the_defaults() -> None:
    pl = plan("tiny", 0, days=2)
    assert sorted({s.session for s in pl.shots if s.role == "query"}) == ["day1_am", "day1_pm", "day2_am", "day2_pm"]
    assert {s.session for s in plan("long-tiny", 0, days=5).shots if s.role == "map"} == {f"day{d}_map" for d in range(5)}
    with pytest.raises(ValueError, match="days"):
        plan("tiny", 0, days=0)


def test_long_events_nightly_restock_resets_and_moved_signs() -> None:
    """Over 120 days of the long-tiny store: emptied shelf slots refill at 06:00, each shelf face
    has its category reset (every item re-placed on one night, some moved to another slot), and
    movable signs are relocated (a new placement moved_from the old, offset along its axis)."""
    pl = plan("long-tiny", 0, days=120)
    shelf = [p for p in pl.world.placements if p.context == "shelf_stock" and p.placed > 0]
    # 06:00 is 20 h after 10:00: the night restock. The rest are items moved to another slot when
    # they left (p_move), at that moment; moved_from is lost where the item never met an image time.
    clock = np.array([((p.placed / HOUR) % 24.0) for p in shelf if p.moved_from is None])
    assert len(clock) > 100 and np.mean(np.abs(clock - 20.0) < 1e-6) > 0.99
    by_night: dict[float, int] = {}
    for p in shelf:
        by_night[round(p.placed / DAY, 3)] = by_night.get(round(p.placed / DAY, 3), 0) + 1
    slots_per_face = {}
    for s in pl.store.slots.values():
        if s.kind == "shelf":
            slots_per_face[s.face] = slots_per_face.get(s.face, 0) + 1
    resets = [t for t, n in by_night.items() if n >= min(slots_per_face.values())]
    assert len(resets) >= len(slots_per_face)  # >= one reset per face in 120 days (period 4-12 weeks)
    night = max(by_night, key=by_night.get)
    moved = [p for p in shelf if round(p.placed / DAY, 3) == night and p.moved_from is not None]
    assert moved and any(pl.world.placements[p.moved_from].slot != p.slot for p in moved)
    signs = [p for p in pl.world.placements if p.kind == "fixture" and p.moved_from is not None]
    for p in signs:
        old = pl.world.placements[p.moved_from]
        assert old.removed == p.placed and old.appearance == p.appearance
        assert 0.5 <= np.abs(p.pos - old.pos).max() <= 1.5 + 1e-9
    assert all(p.appearance.startswith(("wall", "aisle")) for p in signs)


# ----------------------------------------------------------------------------- extend


def test_extend_keeps_old_points_adds_new_ones_with_evidence(long_store: tuple[Path, Path, Path], extended: Path) -> None:
    ds, priors, day0 = long_store
    old, new = PersistentMap.load(day0), PersistentMap.load(extended)
    n = len(old)
    np.testing.assert_array_equal(new.point_ids[:n], old.point_ids)  # old ids (and rows) never change
    for name in ("xyz", "q25", "q75", "votes", "descriptors"):
        np.testing.assert_array_equal(getattr(new, name)[:n], getattr(old, name), err_msg=name)
    np.testing.assert_array_equal(new.bank.k[:n], old.bank.k)
    x = new.meta["extensions"][-1]
    assert x["session"] == "day1_map" and x["registered_by_features"] >= 6 and x["new_points"] == len(new) - n > 5
    assert new.point_ids[n:].min() > old.point_ids.max()
    assert new.meta["sessions"] == ["day0_map", "day1_map"]
    # The session's detections and misses went into the old filters (and only there).
    gained = np.asarray(new.bank.n_obs[:n]) - np.asarray(old.bank.n_obs)
    assert gained.min() >= 0 and (gained > 0).sum() >= x["old_points_detected"] > 50
    assert x["misses"] > 0 and np.all(np.asarray(new.bank.last_time[:n])[gained > 0] >= DAY)
    # New points: priors from the session's masks (oracle priors differ from the background's).
    assert x["new_points_with_prior"] > 0 and np.all(np.asarray(new.bank.t0[n:]) >= DAY)
    # The COLMAP model holds the session's images and the old points' new observations.
    rec = new.reconstruction
    day1 = [im for im in rec.images.values() if im.name.startswith("day1_map/")]
    assert len(day1) == x["registered_by_features"] + x["registered_by_odometry"]
    assert sum(rec.points3D[int(p)].track.length() for p in old.point_ids) > sum(
        old.reconstruction.points3D[int(p)].track.length() for p in old.point_ids)
    # Poses agree with the dataset's through the map's Sim3 (ground truth: a measurement).
    assert x["alignment"]["center_error_median"] < 0.1


def test_extend_new_points_need_three_views(long_store: tuple[Path, Path, Path], extended: Path) -> None:
    """A new point is kept only where at least min_track_length (3) session images observe it: a
    point matched in two views only is mostly a wrong match (repeated products along the shelf)."""
    old, new = PersistentMap.load(long_store[2]), PersistentMap.load(extended)
    rec = new.reconstruction
    lens = [rec.points3D[int(p)].track.length() for p in new.point_ids[len(old):]]
    assert lens and min(lens) >= 3
    assert new.meta["extensions"][-1]["config"]["min_track_length"] == 3
    with pytest.raises(ExtendError, match="min_track_length"):
        old.extend(long_store[0], "day1_map", long_store[2].parent / "never", config={"min_track_length": 1})
    with pytest.raises(ExtendError, match="evidence: choose"):
        old.extend(long_store[0], "day1_map", long_store[2].parent / "never", config={"evidence": "strong"})


def test_extend_walk_evidence_uses_the_detection_model(long_store: tuple[Path, Path, Path], extended: Path,
                                                       tmp_path: Path) -> None:
    """The session's looks at old points carry the calibrated detector's likelihoods, folded per
    point: a detector that finds departed points as often as present ones (P_F = 1 - P_M) tells
    the filters nothing, so the old points' survival is what it was; the built-in calibration
    (P_F 0.18, looks correlated) moves the detected points less than independent looks at P_F 0.05."""
    ds, priors, day0 = long_store
    old = PersistentMap.load(day0)
    n = len(old)
    x = PersistentMap.load(extended).meta["extensions"][-1]
    assert x["evidence"]["evidence"] == "calibrated" and x["evidence"]["detector"] == "built-in calibration"
    assert 0 < x["evidence"]["session_rho"] < 1 and x["evidence"]["points"] >= x["old_points_detected"]
    later = x["time_end"] + 3600.0
    blind = PersistentMap.load(day0)
    blind.meta["detection_model"] = {"p_miss": 0.5, "p_false": 0.5}
    b = blind.extend(ds, "day1_map", tmp_path / "blind", log=lambda s: None)
    assert b.meta["extensions"][-1]["evidence"]["detector"] == "map.json detection_model"
    np.testing.assert_allclose(b.bank.predict_clamped(later)[:n], old.bank.predict_clamped(later), atol=1e-9)
    fixed = PersistentMap.load(day0).extend(ds, "day1_map", tmp_path / "fixed", config={"evidence": "fixed"},
                                            log=lambda s: None)
    cal = PersistentMap.load(extended)
    rec = cal.reconstruction
    day1 = {i for i, im in rec.images.items() if im.name.startswith("day1_map/")}
    seen = np.array([sum(int(e.image_id) in day1 for e in rec.points3D[int(p)].track.elements) >= 2
                     for p in cal.point_ids[:n]])
    assert seen.sum() > 20

    def logit(v: np.ndarray) -> np.ndarray:
        v = np.clip(v, 1e-12, 1 - 1e-12)
        return np.log(v / (1 - v))

    s0 = logit(old.bank.predict_clamped(later)[seen])
    gain_cal = logit(cal.bank.predict_clamped(later)[:n][seen]) - s0
    gain_fixed = logit(fixed.bank.predict_clamped(later)[:n][seen]) - s0
    assert np.median(gain_cal) > 0 and np.median(gain_cal) < 0.5 * np.median(gain_fixed)


def test_extended_map_localizes_the_next_days_queries(long_store: tuple[Path, Path, Path], extended: Path) -> None:
    from presist.reloc.localize import Localizer, select_queries

    ds = D.load(long_store[0])
    loc = Localizer(PersistentMap.load(extended), {"prune": {"threshold": 0.25}})
    res = [loc.localize_one(ds, im) for im in select_queries(ds) if im.session == "day1_pm"]
    assert sum(r.success for r in res) >= 2


def test_mapdir_untouched_and_a_chain_of_extends(long_store: tuple[Path, Path, Path], extended: Path,
                                                 tmp_path: Path) -> None:
    ds, priors, day0 = long_store
    before = _tree_hash(extended)
    two = PersistentMap.load(extended).extend(ds, "day2_map", tmp_path / "day2", priors=priors, log=lambda s: None)
    assert _tree_hash(extended) == before
    assert two.meta["sessions"] == ["day0_map", "day1_map", "day2_map"]
    m1 = PersistentMap.load(extended)
    np.testing.assert_array_equal(two.point_ids[:len(m1)], m1.point_ids)


def test_extend_refuses_bad_sessions(long_store: tuple[Path, Path, Path], extended: Path, tmp_path: Path) -> None:
    ds, priors, day0 = long_store
    m1 = PersistentMap.load(extended)
    with pytest.raises(ExtendError, match="already in the map"):
        m1.extend(ds, "day1_map", tmp_path / "x", log=lambda s: None)
    with pytest.raises(ExtendError, match="already in the map"):
        PersistentMap.load(day0).extend(ds, "day0_map", tmp_path / "x", log=lambda s: None)
    two = m1.extend(ds, "day2_map", tmp_path / "d2", log=lambda s: None)
    with pytest.raises(ExtendError, match="before the map's newest observation"):
        # day1 into a map that holds day2: evidence would go back in time
        PersistentMap.load(day0).extend(ds, "day2_map", tmp_path / "d02", log=lambda s: None).extend(
            ds, "day1_map", tmp_path / "d021", log=lambda s: None)
    with pytest.raises(ExtendError, match="no images in session"):
        two.extend(ds, "day9_map", tmp_path / "x", log=lambda s: None)
    with pytest.raises(ExtendError, match="no images with role 'map'"):
        two.extend(ds, "day2_pm", tmp_path / "x", log=lambda s: None)
    with pytest.raises(ExtendError, match="MAPDIR stays"):
        two.extend(ds, "day2_map", two.root, log=lambda s: None)
    assert not (tmp_path / "x").exists() and not (tmp_path / "d021").exists()


def test_extend_refuses_an_unknown_camera(long_store: tuple[Path, Path, Path], tmp_path: Path) -> None:
    ds0, priors, day0 = long_store
    ds = tmp_path / "dataset"
    shutil.copytree(ds0, ds, symlinks=True)
    lines = [json.loads(x) for x in (ds / "images.jsonl").read_text().splitlines() if x.strip()]
    bad = next(r for r in lines if r["session"] == "day1_map")
    bad["camera"] = "phone"
    (ds / "images.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    cams = json.loads((ds / "cameras.json").read_text())
    cams["phone"] = {"model": "SIMPLE_RADIAL", "width": 320, "height": 240, "params": None}
    (ds / "cameras.json").write_text(json.dumps(cams))
    with pytest.raises(ExtendError, match=rf"{bad['name']}.*camera 'phone'.*unknown intrinsics"):
        PersistentMap.load(day0).extend(ds, "day1_map", tmp_path / "x", log=lambda s: None)
    from presist.reloc import cli

    assert cli.main(["extend", str(day0), str(ds), "--session", "day1_map", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_extend_killed_resumes_to_the_same_map(long_store: tuple[Path, Path, Path], extended: Path,
                                               tmp_path: Path) -> None:
    """A real process SIGKILLed while extracting features leaves no NEWMAP; the rerun resumes from
    the cached features and writes the map an uninterrupted run writes."""
    ds, priors, day0 = long_store
    out = tmp_path / "day1"
    cmd = [sys.executable, "-m", "presist.mapping.extend_cli", str(day0), str(ds), "--session", "day1_map",
           "--out", str(out), "--priors", str(priors)]
    env = {**os.environ, "GLOG_minloglevel": "2"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    feats = tmp_path / "day1.work" / "features"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300 and proc.poll() is None and len(list(feats.rglob("*.npz"))) < 2:
        time.sleep(0.05)
    assert proc.poll() is None, "extend finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "map.json").exists()
    done = len(list(feats.rglob("*.npz")))
    assert 2 <= done < 8
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    a, b = np.load(out / "persistence.npz"), np.load(extended / "persistence.npz")
    for k in b.files:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(np.load(out / "descriptors.npy"), np.load(extended / "descriptors.npy"))


# ----------------------------------------------------------------------------- compact


def test_compact_archives_and_restores(long_store: tuple[Path, Path, Path], extended: Path, tmp_path: Path) -> None:
    ds, priors, _ = long_store
    m = PersistentMap.load(extended)
    at = 3 * DAY
    s = m.bank.predict_clamped(at)
    below = float(np.quantile(s, 0.3))  # whatever the store's lifetimes: about a third retires
    c = m.compact(tmp_path / "c", below=below, at=at, log=lambda x: None)
    gone = m.point_ids[s < below]
    assert len(gone) > 10 and len(c) == len(m) - len(gone)
    assert not np.isin(gone, c.point_ids).any() and not any(c.reconstruction.exists_point3D(int(p)) for p in gone)
    c2 = PersistentMap.load(tmp_path / "c")
    assert c2.archive is not None and sorted(c2.archive.point_ids.tolist()) == sorted(gone.tolist())
    assert c2.meta["compactions"][-1]["retired"] == len(gone)
    # The retired points stay references of the queries' ratio test (never matched).
    from presist.reloc.localize import Localizer, select_queries

    loc = Localizer(c2, {"prune": {"threshold": 0.25}})
    assert loc.map_matcher.n_references == len(gone) and Localizer(m).map_matcher.n_references == 0
    q = next(im for im in select_queries(D.load(ds)) if im.session == "day2_pm")
    res = loc.localize_one(D.load(ds), q)
    assert res.match_info.get("n_references") == len(gone) and (res.kept[1] < len(c2)).all()
    # A wrong retirement undone: ids, positions, filters and tracks come back.
    back = gone[:5]
    r = c2.compact(tmp_path / "r", restore=back.tolist(), log=lambda x: None)
    r2 = PersistentMap.load(tmp_path / "r")
    rows_old, rows_new = m.rows_of(back), r2.rows_of(back)
    np.testing.assert_array_equal(r2.xyz[rows_new], m.xyz[rows_old])
    np.testing.assert_array_equal(np.asarray(r2.bank.log_ratio)[rows_new], np.asarray(m.bank.log_ratio)[rows_old])
    for p in back.tolist():
        assert r2.reconstruction.points3D[p].track.length() == m.reconstruction.points3D[p].track.length()
    assert len(r2.archive) == len(gone) - 5 and len(r) == len(c) + 5
    with pytest.raises(CompactError, match="already in the active map"):
        r2.compact(tmp_path / "x", restore=back.tolist())
    with pytest.raises(CompactError, match="not in the archive"):
        r2.compact(tmp_path / "x", restore=[int(m.point_ids.max()) + 10_000])
    # Extending a compacted map keeps its archive and never reuses an archived id.
    e = c2.extend(ds, "day2_map", tmp_path / "e", priors=priors, log=lambda x: None)
    e2 = PersistentMap.load(tmp_path / "e")
    assert e2.archive is not None and len(e2.archive) == len(gone)
    assert e.point_ids[len(c2):].min() > max(m.point_ids.max(), gone.max())


def test_compact_cli(extended: Path, tmp_path: Path) -> None:
    from presist.reloc import cli

    out = tmp_path / "c"
    assert cli.main(["compact", str(extended), "--out", str(out), "--below", "0.5", "--at", str(40 * DAY)]) == 0
    c = PersistentMap.load(out)
    assert c.archive is not None and len(c.archive) > 0
    assert cli.main(["compact", str(extended), "--out", str(out)]) == 2  # exists: --force to replace
    ids = ",".join(str(int(i)) for i in c.archive.point_ids[:3])
    assert cli.main(["compact", str(out), "--out", str(tmp_path / "r"), "--restore", ids]) == 0
    assert len(PersistentMap.load(tmp_path / "r")) == len(c) + 3
    assert cli.main(["compact", str(out), "--out", str(tmp_path / "r2"), "--restore", "1,x"]) == 2


def test_extended_and_compacted_maps_carry_a_current_search_index(long_store: tuple[Path, Path, Path], extended: Path,
                                                                  tmp_path: Path) -> None:
    """NEWMAP is written by PersistentMap.save, so it holds the matcher's HNSW graph of its own points:
    opened from the file, not rebuilt (mapping.descriptor_index)."""
    from presist.mapping import descriptor_index as di

    m = PersistentMap.load(extended)
    c = m.compact(tmp_path / "c", below=float(np.quantile(m.bank.predict_clamped(3 * DAY), 0.3)), at=3 * DAY,
                  log=lambda x: None)
    for root, pmap in ((extended, m), (tmp_path / "c", PersistentMap.load(tmp_path / "c"))):
        assert (root / di.INDEX_FILE).is_file()
        idx = pmap.descriptor_index(write_back=False, log=lambda s: None)
        assert idx.source == "file" and idx.fingerprint == di.fingerprint(*pmap.search_rows())
    assert len(c) < len(m)
    assert m.search_rows()[0] is m.point_ids  # never compacted: the graph of the map's own rows


def test_compacted_maps_save_the_graph_their_queries_search(long_store: tuple[Path, Path, Path], extended: Path,
                                                            tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """compact, --restore and extend of a compacted map save the graph over the map's rows and then
    the archive's (the whole-map ratio test's rows): a query after a load opens it and builds
    nothing, with the matches and pose of a graph the matcher builds itself; a missing file is
    rebuilt once, with a message, and saved."""
    from presist.mapping import descriptor_index as di
    from presist.reloc.localize import Localizer, select_queries
    from presist.reloc.matching import MapMatcher

    ds_root, priors, _ = long_store
    ds = D.load(ds_root)
    m = PersistentMap.load(extended)
    at = 3 * DAY
    m.compact(tmp_path / "c", below=float(np.quantile(m.bank.predict_clamped(at), 0.3)), at=at, log=lambda x: None)
    c = PersistentMap.load(tmp_path / "c")
    assert c.archive is not None and len(c.archive) > 10
    c.compact(tmp_path / "r", restore=c.archive.point_ids[:3].tolist(), log=lambda x: None)
    c.extend(ds, "day2_map", tmp_path / "e", priors=priors, log=lambda x: None)
    q = next(im for im in select_queries(ds) if im.session == "day2_pm")
    conf = {"prune": {"threshold": 0.25}}
    capsys.readouterr()
    for name in ("c", "r", "e"):
        pm = PersistentMap.load(tmp_path / name)
        assert pm.archive is not None and len(pm.archive) > 0
        ids, desc = pm.search_rows()
        side = json.loads((tmp_path / name / di.META_FILE).read_text())
        assert side["points"] == len(pm) + len(pm.archive) == len(ids)
        assert side["fingerprint"] == di.fingerprint(ids, desc)
        np.testing.assert_array_equal(ids[len(pm):], pm.archive.point_ids)
        loc = Localizer(pm, conf)
        res = loc.localize_one(ds, q)  # the first query: no prepare() before it
        full = loc.map_matcher.full
        assert full.method == "hnsw" and not full._hnsw.built and full._hnsw.index is pm.descriptor_index().index
        assert pm.descriptor_index().source == "file" and res.match_info["n_references"] == len(pm.archive)
        assert "descriptor index" not in capsys.readouterr().err
        # The same matches as the graph the matcher builds over map + archive rows when given none.
        fresh = MapMatcher(loc.desc, loc.conf.match, references=pm.archived_unit_descriptors())
        a, b = loc.map_matcher.match_whole(res.descriptors), fresh.match_whole(res.descriptors)
        assert fresh.full._hnsw.built and len(a) > 50
        np.testing.assert_array_equal(a.query_idx, b.query_idx)
        np.testing.assert_array_equal(a.map_idx, b.map_idx)
    # A compacted map without its graph file: rebuilt once, with a message, and written back; the same query result.
    shutil.copytree(tmp_path / "c", tmp_path / "c2")
    (tmp_path / "c2" / di.INDEX_FILE).unlink()
    res_file = Localizer(PersistentMap.load(tmp_path / "c"), conf).localize_one(ds, q)
    capsys.readouterr()
    pm2 = PersistentMap.load(tmp_path / "c2")
    res2 = Localizer(pm2, conf).localize_one(ds, q)
    err = capsys.readouterr().err
    assert err.count("descriptor index no descriptor_index.faiss") == 1 and "saved to" in err
    assert pm2.descriptor_index().source == "rebuilt"
    np.testing.assert_array_equal(res2.kept[1], res_file.kept[1])
    np.testing.assert_array_equal(res2.ransac.cam_from_world, res_file.ransac.cam_from_world)
    assert (tmp_path / "c2" / di.INDEX_FILE).read_bytes() == (tmp_path / "c" / di.INDEX_FILE).read_bytes()
    assert PersistentMap.load(tmp_path / "c2").descriptor_index(log=pytest.fail).source == "file"


def test_extend_readjust_moves_the_whole_model_and_keeps_every_id(long_store: tuple[Path, Path, Path], extended: Path,
                                                                  tmp_path: Path) -> None:
    """readjust (off by default): after the session, every image and point bundle-adjusted with the
    odometry priors; the same point ids, tracks and rows as without it, old points moved, the
    per-point xyz the model's, the Sim3 re-fitted. Without it the old points stay exactly put."""
    ds, priors, day0 = long_store
    old = PersistentMap.load(day0)
    plain = PersistentMap.load(extended)
    np.testing.assert_array_equal(plain.xyz[:len(old)], old.xyz)  # default: the old model is not re-optimized
    assert plain.meta["extensions"][-1]["readjust"] is None
    r = old.extend(ds, "day1_map", tmp_path / "r", priors=priors, config={"readjust": True}, log=lambda s: None)
    x = r.meta["extensions"][-1]["readjust"]
    assert x["done"] and x["images"] == r.reconstruction.num_reg_images() and x["error_after"] < x["error_before"]
    np.testing.assert_array_equal(r.point_ids, plain.point_ids)
    for pid in r.point_ids[::25].tolist():
        assert r.reconstruction.points3D[pid].track.length() == plain.reconstruction.points3D[pid].track.length()
    model_xyz = np.stack([r.reconstruction.points3D[int(p)].xyz for p in r.point_ids])
    np.testing.assert_allclose(r.xyz, model_xyz)
    shift = np.linalg.norm(r.xyz[:len(old)] - old.xyz, axis=1)
    assert np.median(shift) > 0 and x["point_shift_median"] > 0
    loaded = PersistentMap.load(tmp_path / "r")
    assert loaded.sim3 is not None and loaded.sim3.to_json() != old.sim3.to_json()
    assert loaded.meta["alignment"] == x["alignment_after"]
    with pytest.raises(ExtendError, match="readjust_iterations"):
        old.extend(ds, "day1_map", tmp_path / "bad", config={"readjust": True, "readjust_iterations": 0})
