"""Localization stage: matching -> pruning -> RANSAC -> errors, results file resume, end to end."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from presist.mapping.dataset import ImageRecord
from presist.mapping.persistent_map import PersistentMap
from presist.mapping.sim3 import Sim3
from presist.persistence.filter import FilterBank
from presist.reloc.localize import LocalizeConfig, Localizer, query_seed
from presist.reloc.refine import rodrigues_batch
from presist.reloc.results import ResultsWriter

DAY = 86400.0
F = 700.0
K = np.array([[F, 0, 320.0], [0, F, 240.0], [0, 0, 1.0]])


def _unit(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _desc_uint8(rng, n):
    # RootSIFT-like uint8 rows (unit L2 * 512, clipped), distinct enough for the ratio test.
    f = np.abs(rng.normal(size=(n, 128)))
    return np.clip(np.rint(_unit(f) * 512), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    """A map of 300 long-lived points and 300 short-lived ones (prior median ~1 day).

    At the query (day 6) the short-lived objects have moved: their descriptors still match but
    their 2D positions are unrelated to their map positions (outlier correspondences).
    """
    import pycolmap

    rng = np.random.default_rng(0)
    n_static, n_moved = 300, 300
    n = n_static + n_moved
    Xc = np.c_[rng.uniform(-2.5, 2.5, (n, 2)), rng.uniform(4, 9, n)]  # in the query camera frame
    R_q = rodrigues_batch(np.array([[0.05, 0.2, -0.03]]))[0]
    t_q = np.array([0.2, -0.1, 0.3])
    X_map = (Xc - t_q) @ R_q  # map frame: Xc = R_q X + t_q
    q25 = np.r_[np.full(n_static, 100.0), np.full(n_moved, 0.5)] * DAY
    q75 = np.r_[np.full(n_static, 300.0), np.full(n_moved, 1.5)] * DAY
    bank = FilterBank.from_quantiles(q25, q75, t0=0.0)
    desc = _desc_uint8(rng, n)
    sim3 = Sim3(2.0, rodrigues_batch(np.array([[0.0, 0.0, 0.7]]))[0], np.array([1.0, -2.0, 0.5]))
    pmap = PersistentMap(
        root=None, reconstruction=pycolmap.Reconstruction(), point_ids=np.arange(n, dtype=np.int64),
        xyz=X_map, q25=q25, q75=q75, k=bank.k, lam=bank.lam, t0=bank.t0, votes=np.ones(n, np.int32),
        bank=bank, descriptors=desc, sim3=sim3, meta={"timings": {"S_T_s": 0.25}},
    )
    kp = Xc[:, :2] / Xc[:, 2:] * F + K[:2, 2] + rng.normal(0, 0.7, (n, 2))
    kp[n_static:] = rng.uniform([0, 0], [640, 480], (n_moved, 2))  # moved objects
    qdesc = np.clip(desc.astype(np.int32) + rng.integers(-3, 4, desc.shape), 0, 255).astype(np.uint8)
    # Ground truth cam_from_gt: the centre maps through the Sim3, the rotation loses sim3.R.
    P_map = np.hstack([R_q, t_q[:, None]])
    R_gt = R_q @ sim3.R.T
    t_gt = -R_gt @ sim3.apply(-R_q.T @ t_q)
    im = ImageRecord("q.png", "day6", 6 * DAY, "cam", "query", np.hstack([R_gt, t_gt[:, None]]))
    return pmap, kp, qdesc, im, P_map, n_static


def _run(scene, **conf):
    pmap, kp, qdesc, im, _, _ = scene
    return Localizer(pmap, LocalizeConfig(**conf)).localize_features(im, kp, qdesc, K, None, (640, 480)).row()


def test_pruning_drops_departed_points_and_cuts_iterations(scene):
    *_, n_static = scene
    base = _run(scene, prune={"enabled": False}, seed=1)
    pruned = _run(scene, prune={"threshold": 0.25, "before_matching": False}, seed=1)  # prune the matches
    assert base["method"] == "none" and pruned["method"] == "prune@0.25"
    assert base["n_matches"] == pruned["n_matches"] == 600  # distinct descriptors: every point matches
    assert base["n_kept"] == 600
    assert pruned["n_kept"] == n_static  # the short-lived points are gone at day 6
    assert base["success"] and pruned["success"]
    assert base["inlier_ratio"] == pytest.approx(base["n_inliers"] / 600)
    assert 0.45 < base["inlier_ratio"] < 0.55
    assert pruned["inlier_ratio"] > 0.95
    assert pruned["iterations"] < base["iterations"]
    for r in (base, pruned):
        # Errors are in ground-truth units through the Sim3 (scale 2).
        assert r["t_err"] < 0.05 and r["r_err_deg"] < 0.3
        assert r["time_s"] == pytest.approx(r["time_match_s"] + r["time_prune_s"] + r["time_ransac_s"])
        assert r["st_time_s"] == 0.25
        assert r["days_since_map"] == pytest.approx(6.0)
    assert base["threshold"] is None and pruned["threshold"] == 0.25


def test_prune_before_matching_gives_the_same_kept_set(scene):
    *_, n_static = scene
    r = _run(scene, prune={"threshold": 0.25, "before_matching": True}, seed=1)
    assert r["n_matches"] == r["n_kept"] == n_static
    assert r["success"] and r["inlier_ratio"] > 0.95 and r["prune_before_matching"]


def test_pose_is_in_the_map_frame(scene):
    _, _, _, _, P_map, _ = scene
    r = _run(scene, prune={"threshold": 0.25}, seed=0)
    P = np.asarray(r["cam_from_map"])
    c, c_true = -P[:, :3].T @ P[:, 3], -P_map[:, :3].T @ P_map[:, 3]
    assert np.linalg.norm(c - c_true) < 0.025  # half the gt-unit tolerance (scale 2)


def test_other_estimators_report_no_iterations(scene):
    for est in ("pycolmap", "opencv"):
        r = _run(scene, prune={"threshold": 0.25}, estimator=est)
        assert r["success"] and r["iterations"] is None and r["t_err"] < 0.05


def test_everything_pruned_is_reported_as_a_failure(scene):
    pmap, kp, qdesc, im, _, _ = scene
    late = ImageRecord("late.png", "day900", 900 * DAY, "cam", "query", im.cam_from_world)
    r = Localizer(pmap, LocalizeConfig()).localize_features(late, kp, qdesc, K, None).row()
    assert r["n_kept"] == 0 and not r["success"]
    assert r["inlier_ratio"] is None and r["iterations"] is None and r["t_err"] is None


# The fields of a results.jsonl line, in order: the resume config_ids and every report read them.
ROW_FIELDS = ["image", "session", "time", "method", "n_features", "n_matches", "n_kept", "n_inliers", "inlier_ratio",
              "iterations", "success", "t_err", "r_err_deg", "time_s", "time_match_s", "time_prune_s", "time_ransac_s",
              "time_features_s", "days_since_map", "st_time_s", "estimator", "refine", "threshold",
              "prune_before_matching", "match_info", "cam_from_map", "run_query", "map_load"]


def test_the_result_is_typed_and_the_localizer_keeps_nothing_of_a_query(scene):
    pmap, kp, qdesc, im, _, n_static = scene
    loc = Localizer(pmap, LocalizeConfig(prune={"threshold": 0.25, "before_matching": False}, seed=1))
    _ = loc.map_matcher  # built once per map, before the query
    before, matcher_attrs = dict(vars(loc)), set(vars(loc.map_matcher))
    res = loc.localize_features(im, kp, qdesc, K, None, (640, 480))
    assert vars(loc).keys() == before.keys() and all(vars(loc)[k] is v for k, v in before.items())
    assert set(vars(loc.map_matcher)) == matcher_attrs
    # What the evidence loop and the drawings read, consistent with the row.
    assert res.success and res.cam_from_map.shape == (3, 4)
    assert len(res.matched[0]) == res.n_matches == 600 and res.n_kept == len(res.kept[1]) == n_static
    assert set(res.kept[1].tolist()) <= set(res.matched[1].tolist())
    np.testing.assert_array_equal(res.inlier_rows, res.kept[1][res.inlier_mask])
    np.testing.assert_array_equal(res.inlier_keypoints, kp[res.kept[0][res.inlier_mask]])
    np.testing.assert_allclose(np.linalg.norm(res.descriptors, axis=1), 1.0, rtol=1e-5)
    row = res.row({"map": "M"})
    assert list(row) == ROW_FIELDS + ["map"] and row["n_inliers"] == len(res.inlier_rows) == res.n_inliers
    res.extra["time_evidence_s"] = 0.5  # what the hook after the query adds comes last
    assert list(res.row())[-1] == "time_evidence_s"


def test_query_seed_is_order_independent():
    assert query_seed(0, "a.png") == query_seed(0, "a.png") != query_seed(1, "a.png")


# ----------------------------------------------------------------------------- results file


def test_results_writer_resumes_and_keeps_other_lines(tmp_path):
    p = tmp_path / "results.jsonl"
    w = ResultsWriter(p, "cfgA", "table")
    w.add({"image": "a.png", "method": "table"})
    w.add({"image": "b.png", "method": "table"})
    w.flush()
    # Another method's lines and a torn last line (a killed writer) in the same file.
    with p.open("a") as f:
        f.write(json.dumps({"image": "a.png", "method": "oracle", "config_id": "cfgB"}) + "\n")
        f.write('{"image": "c.png", "meth')
    w2 = ResultsWriter(p, "cfgA", "table")
    assert w2.done == {"a.png", "b.png"}
    w2.add({"image": "c.png", "method": "table"})
    w2.flush()
    rows = [json.loads(line) for line in p.read_text().splitlines()]
    assert sorted((r["method"], r["image"]) for r in rows) == [
        ("oracle", "a.png"), ("table", "a.png"), ("table", "b.png"), ("table", "c.png")
    ]
    # Same method, new configuration: old lines are moved aside, not lost, and redone.
    w3 = ResultsWriter(p, "cfgC", "table")
    assert w3.done == set()
    stale = (tmp_path / "results.jsonl.stale").read_text().splitlines()
    assert len(stale) == 3
    w3.flush()
    assert [json.loads(x)["method"] for x in p.read_text().splitlines()] == ["oracle"]
    assert not any(n.endswith(".tmp") for n in os.listdir(tmp_path))


# ----------------------------------------------------------------------------- end to end (tiny store)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """presist synth (tiny) -> priors oracle -> map, through the CLI as a user runs it."""
    from presist.reloc import cli

    root = tmp_path_factory.mktemp("tiny")
    ds, priors, mapdir = root / "dataset", root / "priors.jsonl", root / "map"
    assert cli.main(["synth", str(ds), "--preset", "tiny"]) == 0
    assert cli.main(["priors", "oracle", str(ds), "--out", str(priors)]) == 0
    assert cli.main(["map", str(ds), "--priors", str(priors), "--out", str(mapdir)]) == 0
    return root, ds, mapdir


def _lines(p: Path) -> list[dict]:
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()]


def test_end_to_end_every_query_is_reported(tiny, capsys):
    from presist.mapping.dataset import load
    from presist.reloc import cli

    root, ds_dir, mapdir = tiny
    ds = load(ds_dir)
    queries = {im.name for im in ds.by_role("query")}
    assert queries
    out = root / "results.jsonl"
    assert cli.main(["localize", str(mapdir), str(ds_dir), "--out", str(out), "--name", "oracle"]) == 0
    assert "localize [oracle]" in capsys.readouterr().out
    rows = _lines(out)
    assert {r["image"] for r in rows} == queries and len(rows) == len(queries)
    keys = {"image", "session", "time", "n_matches", "n_kept", "n_inliers", "inlier_ratio", "iterations",
            "success", "t_err", "r_err_deg", "time_s", "time_match_s", "time_prune_s", "time_ransac_s",
            "method", "days_since_map", "st_time_s"}
    for r in rows:
        assert keys <= set(r)
        assert r["method"] == "oracle" and r["n_kept"] <= r["n_matches"]
        if r["success"]:
            assert r["n_inliers"] >= 12 and r["iterations"] >= 5  # the documented floor
    extent = json.loads((mapdir / "map.json").read_text())["alignment"].get("gt_extent") or 10.0
    # The tiny map (8 images, a few hundred points) does not cover every query well, and repeated
    # products can make a wrong pose win (pycolmap picks the same one): at least half of the
    # queries must localize accurately.
    good = [r for r in rows if r["success"] and r["t_err"] < 0.05 * extent and r["r_err_deg"] < 2.0]
    assert len(good) >= len(rows) / 2, [(r["image"], r["n_matches"], r["n_inliers"], r["t_err"]) for r in rows]

    # Rerun: nothing is recomputed (same lines, same config), and a new method is appended.
    before = out.read_text()
    assert cli.main(["localize", str(mapdir), str(ds_dir), "--out", str(out), "--name", "oracle"]) == 0
    assert out.read_text() == before
    one = sorted(queries)[0]
    assert cli.main(["localize", str(mapdir), str(ds_dir), "--out", str(out), "--no-prune",
                     "--images", one]) == 0
    rows = _lines(out)
    none = [r for r in rows if r["method"] == "none"]
    assert [r["image"] for r in none] == [one] and none[0]["n_kept"] == none[0]["n_matches"]
    assert sum(r["method"] == "oracle" for r in rows) == len(queries)


def test_end_to_end_bad_image_name_is_a_clear_error(tiny, capsys):
    from presist.reloc import cli

    root, ds_dir, mapdir = tiny
    rc = cli.main(["localize", str(mapdir), str(ds_dir), "--out", str(root / "x.jsonl"), "--images", "nope.png"])
    assert rc == 2 and "not query images" in capsys.readouterr().err
