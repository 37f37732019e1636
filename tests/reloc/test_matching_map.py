"""The matching step on a real (tiny synthetic) map: visibility from the COLMAP model, retrieval,
pruning before vs after matching, and process-parallel localization identical to serial."""
from __future__ import annotations

import json

import numpy as np
import pytest

from presist.mapping.dataset import load
from presist.reloc.localize import localize
from presist.reloc.localize_cli import main
from presist.reloc.results import localize_to_file
from presist.reloc.retrieval import map_visibility

TIMING = ("time_s", "time_match_s", "time_prune_s", "time_ransac_s", "time_features_s", "map_load")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from presist.mapping import PersistentMap
    from tests.tiny_map import tiny_map

    ds_dir, _, map_dir = tiny_map(tmp_path_factory)  # shared, read-only: outputs go into root
    return tmp_path_factory.mktemp("tiny_speed"), load(ds_dir), PersistentMap.load(map_dir)


def _rows(*args, **kwargs):
    """results.jsonl's fields of each QueryResult."""
    return [r.row() for r in localize(*args, **kwargs)]


def _strip(rows):
    out = []
    for r in rows:
        r = {k: v for k, v in r.items() if k not in TIMING}
        # which search ran (exact numpy / torch) is not a result: the rows must agree across them
        r["match_info"] = {k: v for k, v in r["match_info"].items() if not k.startswith("time_") and k != "search"}
        out.append(r)
    return out


def test_visibility_rows_are_the_points_each_image_observes(tiny):
    _, _, pmap = tiny
    vis = map_visibility(pmap)
    rec = pmap.reconstruction
    registered = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    assert len(vis) == len(registered) >= 2
    for im, rows in zip(registered, vis):
        ids = {p.point3D_id for p in im.points2D if p.has_point3D()}
        assert set(pmap.point_ids[rows].tolist()) == ids
    # Every point of the model is seen by some image.
    assert len(np.unique(np.concatenate(vis))) == len(pmap)


def test_retrieval_and_pruning_modes_on_a_real_map(tiny):
    root, ds, pmap = tiny
    cache = root / "features"
    full = _rows(pmap, ds, {"prune": {"enabled": False}}, progress=False, feature_cache=cache)
    ret = _rows(pmap, ds, {"prune": {"enabled": False},
                              "match": {"retrieval": {"method": "bow", "k": 2, "min_matches": 0}}},
                   progress=False, feature_cache=cache)
    for a, b in zip(full, ret):
        assert a["match_info"]["n_searched"] == len(pmap)
        info = b["match_info"]
        assert len(info["retrieved"]) == 2 and not info["fallback"]
        assert info["n_searched"] == info["n_candidates"] <= len(pmap)
    assert sum(r["success"] for r in ret) >= sum(r["success"] for r in full) - 1
    before = _rows(pmap, ds, {"prune": {"threshold": 0.25, "before_matching": True}}, progress=False,
                      feature_cache=cache)
    after = _rows(pmap, ds, {"prune": {"threshold": 0.25, "before_matching": False}}, progress=False,
                     feature_cache=cache)
    default = _rows(pmap, ds, {"prune": {"threshold": 0.25}}, progress=False, feature_cache=cache)
    assert [r["n_kept"] for r in default] == [r["n_kept"] for r in after]  # hnsw: after by default
    for b, a in zip(before, after):
        assert b["prune_before_matching"] and not a["prune_before_matching"]
        assert b["n_matches"] == b["n_kept"] and a["n_kept"] <= a["n_matches"]


def test_workers_give_the_serial_rows(tiny):
    pytest.importorskip("threadpoolctl")
    root, ds, pmap = tiny
    conf = {"prune": {"threshold": 0.25}, "match": {"retrieval": {"method": "bow", "k": 3}}}
    serial = _rows(pmap, ds, conf, progress=False, feature_cache=root / "features")
    par = _rows(pmap, ds, conf, progress=False, feature_cache=root / "features", workers=2)
    assert [r["image"] for r in par] == [r["image"] for r in serial]
    assert _strip(par) == _strip(serial)
    # The torch matcher in forked workers gives the numpy rows too.
    tconf = {**conf, "match": {**conf["match"], "backend": "torch", "device": "cpu"}}
    torch_par = _rows(pmap, ds, tconf, progress=False, feature_cache=root / "features", workers=2)
    assert _strip(torch_par) == _strip(serial)
    # The default full-map HNSW search: the graph is built in the parent, searched in the workers.
    hconf = {"prune": {"threshold": 0.25}}
    h_serial = _rows(pmap, ds, hconf, progress=False, feature_cache=root / "features")
    h_par = _rows(pmap, ds, hconf, progress=False, feature_cache=root / "features", workers=2)
    assert _strip(h_par) == _strip(h_serial) and all(r["success"] for r in h_serial)
    # The typed results come back from the workers whole: the inliers the evidence loop reads too.
    typed_s = localize(pmap, ds, hconf, progress=False, feature_cache=root / "features")
    typed_p = localize(pmap, ds, hconf, progress=False, feature_cache=root / "features", workers=2)
    for a, b in zip(typed_s, typed_p):
        assert a.image.name == b.image.name and a.n_inliers == b.n_inliers > 0
        np.testing.assert_array_equal(a.inlier_rows, b.inlier_rows)
        np.testing.assert_array_equal(a.inlier_keypoints, b.inlier_keypoints)
        np.testing.assert_array_equal(a.matched[1], b.matched[1])


def test_cli_options(tiny, capsys):
    root, ds, pmap = tiny
    out = root / "cli.jsonl"
    rc = main([str(pmap.root), str(ds.root), "--out", str(out), "--retrieval", "bow", "--retrieval-k", "3",
               "--workers", "2", "--prune-after-matching", "--feature-cache", str(root / "features")])
    assert rc == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == len(ds.by_role("query"))
    assert all(not r["prune_before_matching"] and len(r["match_info"]["retrieved"]) == 3 for r in rows)
    assert main([str(pmap.root), str(ds.root), "--out", str(out), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(pmap.root), str(ds.root), "--out", str(out), "--prune-before-matching", "--prune-after-matching"])
    # Resuming with the same options redoes nothing.
    assert localize_to_file(pmap.root, ds.root, out, {"prune": {"before_matching": False},
                                                      "match": {"retrieval": {"method": "bow", "k": 3}}}) == rows
