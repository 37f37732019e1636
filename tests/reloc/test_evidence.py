"""The evidence loop on a hand-made map: closed-form misses, occlusion, replay, resume, time order."""
from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from presist.mapping.dataset import Camera, ImageRecord
from presist.mapping.persistent_map import MapError, PersistentMap
from presist.mapping.visibility import MapViews, visibility
from presist.persistence.filter import FilterBank
from presist.persistence.weibull import weibull_from_quantiles
from presist.reloc.evidence import (
    DetectionModel,
    EvidenceError,
    EvidenceLog,
    EvidenceUpdater,
    query_evidence,
    read_log,
    replay,
)
from presist.reloc.localize import QueryResult
from presist.reloc.ransac import PoseResult

DAY = 86400.0
F = 400.0
W, H = 640, 480
CAM = Camera("cam", "PINHOLE", W, H, [F, F, W / 2, H / 2])
K = CAM.K()
DS = SimpleNamespace(cameras={"cam": CAM})
P_M, P_F = 0.7, 0.05
# The old detector (detection = inlier of the final pose): the loop's bookkeeping tests below use it
# with hand-picked inliers; the guided re-detection has its own tests at the end.
INLIER = {"detector": "inlier"}


def _pose(cx: float) -> np.ndarray:
    """Camera at (cx, 0, 0) looking down +z (cam_from_map)."""
    return np.hstack([np.eye(3), np.array([[-cx], [0.0], [0.0]])])


@pytest.fixture()
def world():
    """Points on a wall at z = 10 seen by two map cameras, plus one point hidden behind a nearer one."""
    import pycolmap

    gx, gy = np.meshgrid(np.linspace(-4, 4, 9), np.linspace(-3, 3, 7))
    wall = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, 10.0)]
    front = np.array([[0.5, 0.5, 5.0]])  # projects like the wall point behind it
    hidden = np.array([[1.0, 1.0, 10.0]])  # same ray as `front`, twice as deep
    xyz = np.vstack([wall, front, hidden])
    n = len(xyz)
    q25, q75 = np.full(n, 2.0 * DAY), np.full(n, 10.0 * DAY)
    k, lam = weibull_from_quantiles(q25, q75)
    bank = FilterBank(k, lam, 0.0)
    pmap = PersistentMap(root=None, reconstruction=pycolmap.Reconstruction(), point_ids=np.arange(100, 100 + n),
                         xyz=xyz, q25=q25, q75=q75, k=bank.k, lam=bank.lam, t0=bank.t0,
                         votes=np.ones(n, np.int32), bank=bank, descriptors=np.zeros((n, 128), np.uint8))
    # Map views: every point seen by map cameras at x = 0 and x = 0.5.
    views = MapViews(point_idx=np.r_[np.arange(n), np.arange(n)], image_idx=np.r_[np.zeros(n, int), np.ones(n, int)],
                     point2D_idx=np.zeros(2 * n, int), image_names=["m0", "m1"],
                     centers=np.array([[0.0, 0, 0], [0.5, 0, 0]]))
    return pmap, views


def _query(name: str, t: float) -> ImageRecord:
    return ImageRecord(name, f"s{int(t // DAY)}", t, "cam", "query", None)


def _result(im, inlier_rows, cx=0.0, success=True, kp=None, qdesc=None, inlier_kp=None, threshold=None):
    """What the localizer gives the evidence loop: the pose at camera x = ``cx`` with
    ``inlier_rows`` as its inliers; ``kp`` / ``qdesc`` the query's other keypoints and unit
    descriptors (the re-detection searches them); ``inlier_kp`` the inliers' own keypoints
    (default: far outside the image, in no search window); ``threshold``: the query was pruned."""
    inl = np.asarray(inlier_rows, dtype=np.int64)
    other = np.asarray([] if kp is None else kp, dtype=np.float64).reshape(-1, 2)
    own = np.full((inl.size, 2), -1e4) if inlier_kp is None else np.asarray(inlier_kp, np.float64).reshape(-1, 2)
    keypoints = np.vstack([other, own])
    desc = np.zeros((len(keypoints), 128), np.float32)
    if qdesc is not None:
        desc[: len(other)] = np.asarray(qdesc, np.float32).reshape(-1, 128)
    q = np.arange(len(other), len(keypoints))
    pose = PoseResult(success, _pose(cx), np.ones(inl.size, bool), inl.size, 100)
    return QueryResult(image=im, method="test", keypoints=keypoints, descriptors=desc, matched=(q, inl), kept=(q, inl),
                       n_matches=inl.size, ransac=pose, ran=True, t_err=None, r_err_deg=None, time_match_s=0.0,
                       time_prune_s=0.0, days_since_map=0.0, st_time_s=None, estimator="ours", refine="lm",
                       threshold=threshold, prune_before_matching=False)


def _closed_form(k: float, lam: float, times: list[float], t: float, pm: float, pf: float) -> float:
    """p(present at t | N misses at `times`): sum over the interval the survival time falls in."""
    S = lambda x: np.exp(-((x / lam) ** k))  # noqa: E731
    ts = [0.0, *times]
    n = len(times)
    evidence = sum((S(ts[i]) - S(ts[i + 1])) * pm**i * (1 - pf) ** (n - i) for i in range(n)) + S(ts[n]) * pm**n
    return float(S(t) * pm**n / evidence)


def _recorded(rec: dict, pid: int) -> tuple:
    """(kind, P_M, P_F) a log record gave point ``pid``."""
    if pid in rec["detected"]:
        j = rec["detected"].index(pid)
        return "det", rec["p_miss_detected"][j], rec["p_false_detected"][j]
    j = rec["missed"].index(pid)
    return "miss", rec["p_miss_missed"][j], rec["p_false_missed"][j]


@pytest.mark.parametrize("fold", ["independent", "session"])
def test_misses_from_good_views_lower_survival_as_the_closed_form_says(world, tmp_path, fold):
    pmap, views = world
    model = DetectionModel(p_miss=P_M, p_false=P_F, session_rho=1.0, **INLIER)  # rho 1: one observation per session
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", model, views=views, fold=fold)
    target = 30  # a wall point in the middle, seen head-on
    others = [i for i in range(len(pmap.xyz)) if i != target]
    times = [1.0 * DAY, 1.5 * DAY, 2.0 * DAY, 3.0 * DAY]  # sessions s1, s1, s2, s3
    for j, t in enumerate(times):
        up.after_query(_result(_query(f"q{j}", t), others), DS)
    rec = read_log(tmp_path / "ev.jsonl").records
    assert all(int(pmap.point_ids[target]) in r["missed"] for r in rec)
    got = float(pmap.survival_of([pmap.point_ids[target]], 4 * DAY)[0])
    # One effective observation per session: the two misses of s1 are one miss, at s1's last look.
    eff = times if fold == "independent" else times[1:]
    want = _closed_form(float(pmap.k[target]), float(pmap.lam[target]), eff, 4 * DAY, P_M, P_F)
    assert got == pytest.approx(want, rel=1e-9)
    assert int(pmap.bank.n_obs[target]) == len(eff)
    prior = float(pmap.bank.prior_survival(4 * DAY, target))
    assert got < prior
    # The detected points went up instead.
    assert float(pmap.survival_of([pmap.point_ids[0]], 4 * DAY)[0]) > prior


def test_occluded_point_gets_no_miss_and_bad_views_none_either(world):
    pmap, views = world
    hidden, front = len(pmap.xyz) - 1, len(pmap.xyz) - 2
    vis = visibility(pmap.xyz, views, _pose(0.0), K, None, (W, H))
    assert vis.in_image[hidden] and vis.occluded[hidden] and not vis.expected[hidden]
    assert vis.expected[front]
    ev = query_evidence(pmap, views, _pose(0.0), K, None, (W, H), np.zeros(0, np.int64), DetectionModel(**INLIER))
    assert hidden not in ev.rows and front in ev.rows
    # A view 60 degrees off every map view: nothing is expected, so nothing is missed.
    R = np.array([[0.5, 0, -np.sqrt(3) / 2], [0, 1, 0], [np.sqrt(3) / 2, 0, 0.5]])
    c = np.array([-10 * np.sqrt(3) / 2 * 2, 0, 10 - 10 * 0.5 * 2])  # looks at the wall centre from the side
    oblique = np.hstack([R, (-R @ c)[:, None]])
    vis2 = visibility(pmap.xyz, views, oblique, K, None, (W, H))
    assert vis2.in_image.any() and not vis2.expected.any()


def test_replayed_log_gives_the_identical_bank(world, tmp_path):
    pmap, views = world
    original = pmap.bank.copy()
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), views=views)
    rng = np.random.default_rng(0)
    for j in range(6):
        inl = rng.choice(len(pmap.xyz), 20, replace=False)
        up.after_query(_result(_query(f"q{j}", DAY * (1 + j / 3)), inl, cx=0.1 * j), DS)
    up.after_query(_result(_query("failed", 4 * DAY), [], success=False), DS)
    pmap_fresh = replace(pmap, bank=original)
    again = replay(pmap_fresh, tmp_path / "ev.jsonl")
    for k_, v in pmap.bank.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[k_], v, err_msg=k_)
    assert read_log(tmp_path / "ev.jsonl").records[-1]["localized"] is False


def _run(pmap, views, log, queries, stop_after=None):
    up = EvidenceUpdater(pmap, log, DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), views=views)
    for j, (name, t, inl) in enumerate(queries):
        if stop_after is not None and j >= stop_after:
            break
        up.after_query(_result(_query(name, t), inl), DS)
    return up


@pytest.mark.parametrize("kill", ["stop_after_k", "torn_record"])
def test_resume_after_a_kill_counts_nothing_twice(world, tmp_path, kill):
    pmap, views = world
    fresh = lambda: replace(pmap, bank=pmap.bank.copy())  # noqa: E731
    rng = np.random.default_rng(1)
    queries = [(f"q{j}", DAY * (1 + j), rng.choice(len(pmap.xyz), 15, replace=False)) for j in range(5)]
    ref = fresh()
    _run(ref, views, tmp_path / "ref.jsonl", queries)

    log = tmp_path / "ev.jsonl"
    first = fresh()
    _run(first, views, log, queries, stop_after=3)
    if kill == "torn_record":
        data = log.read_bytes()
        last_start = data.rstrip(b"\n").rfind(b"\n") + 1
        log.write_bytes(data[: last_start + (len(data) - last_start) // 2])  # killed inside record 3
        assert read_log(log).torn_at is not None
    resumed = fresh()
    # The rerun replays the log, then goes through *all* queries: the ones in the log are skipped.
    _run(resumed, views, log, queries)
    names = [r["image"] for r in read_log(log).records]
    assert names == [q[0] for q in queries]
    for k_, v in ref.bank.to_arrays().items():
        np.testing.assert_array_equal(resumed.bank.to_arrays()[k_], v, err_msg=k_)


def test_time_going_backwards_is_an_error_and_changes_nothing(world, tmp_path):
    pmap, views = world
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", DetectionModel(**INLIER), views=views)
    up.after_query(_result(_query("late", 3 * DAY), [0, 1]), DS)
    before = pmap.bank.to_arrays()
    with pytest.raises(EvidenceError, match="time order"):
        up.after_query(_result(_query("early", 2 * DAY), [0, 1]), DS)
    for k_, v in pmap.bank.to_arrays().items():
        np.testing.assert_array_equal(v, before[k_])
    # A record older than a point's last observation (hand-written log): an error naming the line.
    lines = (tmp_path / "ev.jsonl").read_text().splitlines()
    rec = json.loads(lines[1])
    rec.update(image="older", time=1.0 * DAY)
    (tmp_path / "bad.jsonl").write_text("\n".join([lines[0], lines[1], json.dumps(rec)]) + "\n")
    with pytest.raises(EvidenceError, match=r"bad.jsonl:3.*time order"):
        replay(pmap, tmp_path / "bad.jsonl")


def test_log_of_another_map_and_unknown_ids_are_rejected(world, tmp_path):
    pmap, views = world
    EvidenceLog(tmp_path / "ev.jsonl", pmap, DetectionModel())
    other = replace(pmap, point_ids=pmap.point_ids + 1000)
    with pytest.raises(EvidenceError, match="another map"):
        EvidenceLog(tmp_path / "ev.jsonl", other, DetectionModel())
    with pytest.raises(MapError, match="not in the map"):
        pmap.observe([5], False, DAY, 0.5, 0.05)
    pmap.observe([100, 101], [True, False], DAY, 0.5, 0.05)
    assert pmap.bank.n_obs[:2].tolist() == [1, 1]


def test_detection_model_bins_and_validation():
    m = DetectionModel(p_miss=[[0.5, 0.6, 0.7], [0.6, 0.7, 0.8], [0.7, 0.8, 0.9]], p_false=0.02)
    got = m.p_miss_at(np.array([0.0, 15.0, 25.0, 80.0, np.inf]), np.array([1.0, 0.7, 1.7, 3.0, np.inf]))
    assert got.tolist() == [0.5, 0.7, 0.9, 0.9, 0.9]
    with pytest.raises(EvidenceError, match="p_miss must be"):
        DetectionModel(p_miss=[[0.5, 0.6]])
    with pytest.raises(EvidenceError, match="p_false must be in"):
        DetectionModel(p_false=0.0)
    with pytest.raises(EvidenceError, match="unknown"):
        DetectionModel.from_dict({"p_mis": 0.5})


def test_points_dropped_by_pruning_get_no_miss(world, tmp_path):
    pmap, views = world
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), views=views)
    rows = np.arange(10)
    pmap.bank.update(rows, False, 1.9 * DAY, 0.01, 0.5)  # strong misses: these points fall below 0.25
    assert (pmap.bank.predict_clamped(2 * DAY, rows) < 0.25).all()
    up.after_query(_result(_query("q", 2 * DAY), [20, 21], threshold=0.25), DS)
    rec = read_log(tmp_path / "ev.jsonl").records[0]
    assert not set(pmap.point_ids[rows].tolist()) & set(rec["missed"])
    assert len(rec["missed"]) > 20  # the rest of the wall is missed


def test_gain_table_reports_the_share_of_the_achievable_gain_per_day():
    from presist.reloc.gain import gain_markdown, gain_table

    def row(method, day, ratio, iters):
        return {"method": method, "image": f"{method}{day}", "days_since_map": day + 0.1,
                "inlier_ratio": ratio, "iterations": iters, "success": True}

    rows = [row("none", 1, 0.60, 100), row("existence", 1, 0.70, 60), row("table+evidence", 1, 0.65, 90),
            row("none", 2, 0.50, 100), row("existence", 2, 0.50, 100), row("table+evidence", 2, 0.55, 80)]
    t = gain_table(rows)
    assert t["1"]["table+evidence"]["share_inliers"] == pytest.approx(0.5)
    assert t["1"]["table+evidence"]["share_iterations"] == pytest.approx(0.25)
    assert t["2"]["table+evidence"]["share_inliers"] is None  # existence gains nothing on day 2
    assert t["1"]["none"]["share_inliers"] == 0.0 and t["1"]["existence"]["share_inliers"] == 1.0
    md = gain_markdown(t)
    assert "| 1 | 60.0 (0%) | 70.0 (100%) | 65.0 (50%) |" in md and "-0%" not in md


# ----------------------------------------------------------------------------- guided re-detection


def _unit(rng, n):
    d = rng.normal(size=(n, 128))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture()
def guided(world):
    """The wall map with distinct unit descriptors, and a query at the map pose: keypoints 3 px off
    the projections of chosen points."""
    pmap, views = world
    rng = np.random.default_rng(7)
    pmap.map_desc = _unit(rng, len(pmap.xyz))
    vis = visibility(pmap.xyz, views, _pose(0.0), K, None, (W, H))
    return pmap, views, vis, rng


def test_guided_refound_point_is_a_detection_and_a_changed_descriptor_a_miss(guided, tmp_path):
    pmap, views, vis, rng = guided
    model = DetectionModel(p_miss=P_M, p_false=P_F, detector="guided", radius_px=8.0, max_distance=0.5)
    same, changed, far = 30, 31, 32  # three expected-visible wall points
    assert vis.expected[[same, changed, far]].all()
    noisy = pmap.map_desc[same] + 0.01 * _unit(rng, 1)[0]  # the same feature, slightly different
    kp = [vis.uv[same] + [3.0, 0.0], vis.uv[changed] + [0.0, 3.0], vis.uv[far] + [20.0, 0.0]]
    qdesc = [noisy / np.linalg.norm(noisy), _unit(rng, 1)[0], pmap.map_desc[far]]  # `far`: right descriptor, 20 px off
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", model, views=views, map_desc=pmap.map_desc)
    up.after_query(_result(_query("q", DAY), [0], kp=kp, qdesc=qdesc), DS)
    rec = read_log(tmp_path / "ev.jsonl").records[0]
    ids = pmap.point_ids
    assert int(ids[0]) in rec["detected"]  # an inlier is a detection as before
    assert int(ids[same]) in rec["detected"]  # not an inlier, but re-found near its projection
    assert int(ids[changed]) in rec["missed"]  # a keypoint is there, but another descriptor
    assert int(ids[far]) in rec["missed"]  # outside the window: not searched that far
    # The same query with the old detector: the re-found point is a miss.
    up2 = EvidenceUpdater(replace(pmap, bank=pmap.bank.copy()), tmp_path / "ev_inlier.jsonl",
                          DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), views=views)
    up2.after_query(_result(_query("q", DAY), [0], kp=kp, qdesc=qdesc), DS)
    assert int(ids[same]) in read_log(tmp_path / "ev_inlier.jsonl").records[0]["missed"]


def test_guided_occluded_point_gets_nothing_even_with_its_descriptor_in_the_image(guided):
    pmap, views, vis, rng = guided
    hidden, front = len(pmap.xyz) - 1, len(pmap.xyz) - 2
    assert vis.occluded[hidden] and np.allclose(vis.uv[hidden], vis.uv[front])
    model = DetectionModel(detector="guided", max_distance=0.5)
    kp = [vis.uv[hidden] + [1.0, 1.0]]
    ev = query_evidence(pmap, views, _pose(0.0), K, None, (W, H), np.zeros(0, np.int64), model,
                        kp=np.asarray(kp), qdesc=pmap.map_desc[[hidden]], map_desc=pmap.map_desc)
    assert hidden not in ev.rows  # occluded: neither detected nor missed
    assert front in ev.rows[~ev.detected]  # the point in front is there to be seen, and its descriptor is not


def test_guided_pruned_points_can_be_refound(guided, tmp_path):
    pmap, views, vis, rng = guided
    rows = np.arange(10)
    pmap.bank.update(rows, False, 1.9 * DAY, 0.01, 0.5)
    assert (pmap.bank.predict_clamped(2 * DAY, rows) < 0.25).all()
    model = DetectionModel(p_miss=P_M, p_false=P_F, detector="guided", max_distance=0.5)
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", model, views=views, map_desc=pmap.map_desc)
    exp = rows[vis.expected[rows]]
    assert exp.size >= 5
    res = _result(_query("q", 2 * DAY), [20, 21], kp=vis.uv[exp[:3]], qdesc=pmap.map_desc[exp[:3]], threshold=0.25)
    before = pmap.bank.predict_clamped(2 * DAY, exp)
    up.after_query(res, DS)
    rec = read_log(tmp_path / "ev.jsonl").records[0]
    # Pruned, so never matched, yet re-found (detections) or searched and not found (misses).
    assert set(pmap.point_ids[exp[:3]].tolist()) <= set(rec["detected"])
    assert set(pmap.point_ids[exp[3:]].tolist()) <= set(rec["missed"])
    after = pmap.bank.predict_clamped(2 * DAY, exp)
    assert (after[:3] > before[:3]).all() and (after[3:] < before[3:]).all()


def test_window_distance_is_the_nearest_descriptor_inside_the_radius():
    from presist.reloc.evidence import window_match

    def window_distance(*a, **kw):
        return window_match(*a, **kw)[0]

    rng = np.random.default_rng(3)
    md = _unit(rng, 3)
    kp = np.array([[10.0, 10.0], [12.0, 10.0], [100.0, 100.0]])
    qd = np.stack([_unit(rng, 1)[0], md[0], md[1]])
    d = window_distance(np.array([[11.0, 10.0], [50.0, 50.0], [101.0, 100.0]]), md, kp, qd, radius_px=5.0)
    assert d[0] == pytest.approx(0.0, abs=1e-3)  # of the two keypoints in the window, the matching one
    assert np.isinf(d[1])  # no keypoint within 5 px
    want = np.linalg.norm(md[2] - md[1])
    assert d[2] == pytest.approx(want, rel=1e-5)  # one keypoint, another point's descriptor
    assert window_distance(np.zeros((2, 2)), md[:2], np.zeros((0, 2)), np.zeros((0, 128)), 5.0).tolist() == [np.inf] * 2


def test_detection_model_detector_field_and_old_stored_models():
    with pytest.raises(EvidenceError, match="detector must be one of"):
        DetectionModel(detector="magic")
    with pytest.raises(EvidenceError, match="max_distance"):
        DetectionModel(max_distance=0.0)
    # A model stored before the guided detector (no "detector" field) was calibrated on inliers.
    old = DetectionModel.inlier_default().to_dict()
    for k in ("detector", "radius_px", "max_distance"):
        old.pop(k)
    assert DetectionModel.from_dict(old).detector == "inlier"
    assert DetectionModel().detector == "graded"  # the shipped default (persistence/data/detection_model.json)
    with pytest.raises(EvidenceError, match="needs the query's keypoints"):
        query_evidence(SimpleNamespace(xyz=np.zeros((1, 3))), MapViews(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int),
                       [], np.zeros((0, 3))), _pose(0.0), K, None, (W, H), np.zeros(0, np.int64), DetectionModel())


def _graded_model():
    """Outcomes: inlier, d < 0.3, [0.3, 0.6), >= 0.6, no keypoint; the same rates in every bin."""
    present = [0.4, 0.3, 0.1, 0.1, 0.1]
    departed = [0.05, 0.05, 0.1, 0.4, 0.4]
    tab = lambda v: [[[x] * 3 for _ in range(3)] for x in v]  # noqa: E731
    return DetectionModel(detector="graded", distance_edges=[0.3, 0.6], offset_edges=[], p_outcome={"present": tab(present),
                          "departed": tab(departed)})


def test_graded_outcomes_carry_their_own_likelihoods_through_the_log(guided, tmp_path):
    pmap, views, vis, rng = guided
    model = _graded_model()
    close, changed, empty = 30, 31, 32
    near = pmap.map_desc[close] + 0.02 * _unit(rng, 1)[0]
    kp = [vis.uv[close] + [2.0, 0.0], vis.uv[changed] + [0.0, 2.0]]
    qdesc = [near / np.linalg.norm(near), _unit(rng, 1)[0]]  # `changed`: a random descriptor, d ~ 1.4
    original = pmap.bank.copy()
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", model, views=views, map_desc=pmap.map_desc)
    up.after_query(_result(_query("q", DAY), [0], kp=kp, qdesc=qdesc), DS)
    rec = read_log(tmp_path / "ev.jsonl").records[0]

    def rates(row):
        return _recorded(rec, pmap.point_ids.tolist()[row])

    # Detection: P_M = 1 - P(outcome | present), P_F = P(outcome | departed); miss: P_M = P(o | present),
    # P_F = 1 - P(o | departed) -- so the filter sees exactly the outcome's likelihoods.
    assert rates(0) == ("det", pytest.approx(0.6), pytest.approx(0.05))  # inlier
    assert rates(close) == ("det", pytest.approx(0.7), pytest.approx(0.05))  # re-found, d < 0.3
    assert rates(changed) == ("miss", pytest.approx(0.1), pytest.approx(0.6))  # a keypoint, another descriptor
    assert rates(empty) == ("miss", pytest.approx(0.1), pytest.approx(0.6))  # no keypoint in the window
    hidden = len(pmap.xyz) - 1
    assert pmap.point_ids.tolist()[hidden] not in rec["detected"] + rec["missed"]  # occluded: nothing
    assert json.loads((tmp_path / "ev.jsonl").read_text().splitlines()[0])["version"] == 3
    again = replay(replace(pmap, bank=original), tmp_path / "ev.jsonl")
    for k_, v in pmap.bank.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[k_], v, err_msg=k_)


def test_version_1_logs_still_replay(world, tmp_path):
    pmap, views = world
    original = pmap.bank.copy()
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), views=views)
    up.after_query(_result(_query("q", DAY), [0, 1, 2]), DS)
    lines = (tmp_path / "ev.jsonl").read_text().splitlines()
    head = json.loads(lines[0])
    head["version"] = 1
    (tmp_path / "v1.jsonl").write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    again = replay(replace(pmap, bank=original), tmp_path / "v1.jsonl")
    np.testing.assert_array_equal(again.to_arrays()["n_obs"], pmap.bank.to_arrays()["n_obs"])
    head["version"] = 4
    (tmp_path / "v4.jsonl").write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    with pytest.raises(EvidenceError, match="version 4"):
        replay(replace(pmap, bank=original), tmp_path / "v4.jsonl")


def test_graded_model_needs_its_outcome_tables():
    with pytest.raises(EvidenceError, match="needs p_outcome"):
        DetectionModel(detector="graded", p_outcome=None)
    m = _graded_model().to_dict()
    m["p_outcome"]["present"] = m["p_outcome"]["present"][:-1]
    with pytest.raises(EvidenceError, match="p_outcome\\['present'\\] must be"):
        DetectionModel.from_dict(m)
    got = _graded_model().outcomes(np.array([True, False, False, False, False]), np.array([0.0, 0.1, 0.3, 0.9, np.inf]))
    assert got.tolist() == [0, 1, 2, 3, 4]


def test_constant_rate_overrides_turn_the_graded_default_into_the_guided_detector():
    from presist.reloc.evidence import resolve_model

    m = resolve_model(SimpleNamespace(meta={}), p_miss=0.6)
    assert m.detector == "guided" and m.p_miss == 0.6 and "graded -> guided" in m.source
    assert resolve_model(SimpleNamespace(meta={})).detector == "graded"


# ----------------------------------------------------------------------------- offset bins (graded)


def _offset_model():
    """Outcome kinds inlier, d < 0.3, [0.3, 0.6), >= 0.6, each split at 1 px of offset, then no
    keypoint: a keypoint on the projection speaks for the point, one 2 px off (an identical item
    restocked a little aside) against it."""
    #           inlier <1, >=1 | d<.3 <1, >=1 | .3-.6 | >=.6 | none
    present = [0.40, 0.02, 0.20, 0.02, 0.05, 0.05, 0.05, 0.05, 0.16]
    departed = [0.02, 0.20, 0.02, 0.20, 0.05, 0.05, 0.10, 0.10, 0.26]
    tab = lambda v: [[[x] * 3 for _ in range(3)] for x in v]  # noqa: E731
    return DetectionModel(detector="graded", distance_edges=[0.3, 0.6], offset_edges=[1.0],
                          p_outcome={"present": tab(present), "departed": tab(departed)})


def test_offset_outcome_index_layout():
    m = _offset_model()
    assert m.n_offsets == 2 and m.n_outcomes == 9 and m.uses_offset
    got = m.outcomes(np.array([True, True, False, False, False, False]), np.array([0.0, 0.0, 0.1, 0.1, 0.9, np.inf]),
                     np.array([0.3, 2.0, 0.99, 1.0, 0.2, np.inf]))
    assert got.tolist() == [0, 1, 2, 3, 6, 8]
    with pytest.raises(EvidenceError, match="offset"):
        m.outcomes(np.array([True]), np.array([0.0]))  # the offset is part of the outcome
    with pytest.raises(EvidenceError, match="offset_edges"):
        DetectionModel(offset_edges=[2.0, 1.0])


def test_window_match_gives_the_offset_of_the_nearest_descriptor():
    from presist.reloc.evidence import window_match

    rng = np.random.default_rng(5)
    md = _unit(rng, 2)
    kp = np.array([[10.0, 10.0], [12.0, 10.0]])  # a foreign feature 0 px off, the point's own 2 px off
    qd = np.stack([_unit(rng, 1)[0], md[0]])
    d, off = window_match(np.array([[10.0, 10.0], [50.0, 50.0]]), md, kp, qd, radius_px=5.0)
    assert d[0] == pytest.approx(0.0, abs=1e-3) and off[0] == pytest.approx(2.0)
    assert np.isinf(d[1]) and np.isinf(off[1])


def test_offset_keypoints_count_as_their_calibrated_outcomes(guided, tmp_path):
    """The same descriptor on the projection or 2 px off it: detection with the near bin's rates,
    miss with the far bin's; an inlier by its reprojection error."""
    pmap, views, vis, rng = guided
    model = _offset_model()
    on, aside = 30, 31
    in_on, in_aside = 0, 1
    kp = [vis.uv[on] + [0.3, 0.0], vis.uv[aside] + [0.0, 2.0]]
    qdesc = [pmap.map_desc[on], pmap.map_desc[aside]]  # d = 0: the same feature for both
    res = _result(_query("q", DAY), [in_on, in_aside], kp=kp, qdesc=qdesc,
                  inlier_kp=np.array([vis.uv[in_on] + [0.5, 0.0], vis.uv[in_aside] + [2.5, 0.0]]))
    original = pmap.bank.copy()
    up = EvidenceUpdater(pmap, tmp_path / "ev.jsonl", model, views=views, map_desc=pmap.map_desc)
    up.after_query(res, DS)
    rec = read_log(tmp_path / "ev.jsonl").records[0]

    def rates(row):
        return _recorded(rec, pmap.point_ids.tolist()[row])

    assert rates(in_on) == ("det", pytest.approx(0.60), pytest.approx(0.02))  # inlier, 0.5 px
    assert rates(in_aside) == ("miss", pytest.approx(0.02), pytest.approx(0.80))  # inlier, 2.5 px: restock-like
    assert rates(on) == ("det", pytest.approx(0.80), pytest.approx(0.02))  # re-found d < 0.3, 0.3 px
    assert rates(aside) == ("miss", pytest.approx(0.02), pytest.approx(0.80))  # same descriptor, 2 px off
    again = replay(replace(pmap, bank=original), tmp_path / "ev.jsonl")
    np.testing.assert_array_equal(again.to_arrays()["n_obs"], pmap.bank.to_arrays()["n_obs"])
    # Without the inliers' keypoints the offset of an inlier is unknown: an error, not a guess.
    with pytest.raises(EvidenceError, match="inlier_kp"):
        query_evidence(pmap, views, _pose(0.0), K, None, (W, H), np.array([in_on]), model, kp=np.asarray(kp),
                       qdesc=np.asarray(qdesc, np.float32), map_desc=pmap.map_desc)


def test_models_stored_before_the_offset_bins_still_load():
    m = _graded_model().to_dict()
    m.pop("offset_edges")  # map.json / log headers / --detection-model files written before the field
    old = DetectionModel.from_dict(m)
    assert old.offset_edges == [] and old.n_outcomes == 5 and not old.uses_offset
    got = old.outcomes(np.array([True, False, False]), np.array([0.0, 0.1, np.inf]))  # no offsets needed
    assert got.tolist() == [0, 1, 4]


def test_session_fold_is_one_observation_with_the_geometric_mean_likelihoods(world):
    """Looks at a point within one session count as one effective observation (the tempered
    likelihood, weight one per session); a later session's look adds up as independent."""
    from presist.reloc.evidence import RecordFolder

    pmap, views = world
    pid = int(pmap.point_ids[3])

    def rec(name, session, t, det, pm, pf):
        d = {"detected": [pid], "missed": []} if det else {"detected": [], "missed": [pid]}
        return {"kind": "query", "image": name, "session": session, "time": t, "localized": True, **d,
                "p_miss_detected": [pm] if det else [], "p_miss_missed": [] if det else [pm], "p_false": pf,
                "p_false_detected": [pf] if det else [], "p_false_missed": [] if det else [pf]}

    looks = [rec("a", "s1", 1.0 * DAY, True, 0.3, 0.1), rec("b", "s1", 1.1 * DAY, False, 0.6, 0.2),
             rec("c", "s1", 1.2 * DAY, False, 0.5, 0.3), rec("d", "s2", 2.0 * DAY, False, 0.4, 0.1)]
    folder = RecordFolder(pmap.bank.copy(), pmap, "session")
    for r in looks:
        folder.apply(r)
    # By hand: L1 = (0.7 * 0.6 * 0.5)^(1/3), L0 = (0.1 * 0.8 * 0.7)^(1/3) at the session's last look, then s2's miss.
    want = pmap.bank.copy()
    l1, l0 = (0.7 * 0.6 * 0.5) ** (1 / 3), (0.1 * 0.8 * 0.7) ** (1 / 3)
    want.update(3, True, 1.2 * DAY, 1 - l1, l0)
    want.update(3, False, 2.0 * DAY, 0.4, 0.1)
    assert float(folder.bank.predict(3 * DAY, 3)) == pytest.approx(float(want.predict(3 * DAY, 3)), rel=1e-9)
    assert int(folder.bank.n_obs[3]) == 2 and folder.n_folded == 2
    indep = RecordFolder(pmap.bank.copy(), pmap, "independent")
    for r in looks:
        indep.apply(r)
    assert int(indep.bank.n_obs[3]) == 4
    # The same miss three times in a session is one miss, not three.
    three = RecordFolder(pmap.bank.copy(), pmap, "session")
    for j in range(3):
        three.apply(rec(f"m{j}", "s1", (1.0 + j / 10) * DAY, False, 0.6, 0.2))
    one = pmap.bank.copy()
    one.update(3, False, 1.2 * DAY, 0.6, 0.2)
    assert float(three.bank.predict(3 * DAY, 3)) == pytest.approx(float(one.predict(3 * DAY, 3)), rel=1e-9)


def test_support_test_leaves_points_beside_a_nearer_surface_unsearched(world):
    """A wall point with a much nearer map point projecting 10 px from it (something in front the
    map knows only sparsely) is neither detected nor missed; the same point without it is missed."""
    import pycolmap

    pmap, views = world
    model = _graded_model()
    assert model.support == {"radius_px": 24.0, "depth_tol": 0.5}  # the shipped test
    target = 30
    vis = visibility(pmap.xyz, views, _pose(0.0), K, None, (W, H))
    assert vis.expected[target]
    near = pmap.xyz[target] * 0.3 + np.array([0.075, 0.0, 0.0])  # depth 3 (< 0.5 x 10), ~10 px aside
    xyz = np.vstack([pmap.xyz, near])
    n = len(xyz)
    bank = FilterBank(np.ones(n), np.full(n, 10 * DAY), 0.0)
    pm2 = PersistentMap(root=None, reconstruction=pycolmap.Reconstruction(), point_ids=np.arange(100, 100 + n), xyz=xyz,
                        q25=np.ones(n), q75=np.full(n, 2.0), k=bank.k, lam=bank.lam, t0=bank.t0, votes=np.ones(n, np.int32),
                        bank=bank, descriptors=None)
    views2 = MapViews(np.r_[views.point_idx, n - 1], np.r_[views.image_idx, 0], np.r_[views.point2D_idx, 0],
                      views.image_names, views.centers)
    rng = np.random.default_rng(2)
    md = _unit(rng, n)
    kw = dict(kp=np.zeros((0, 2)), qdesc=np.zeros((0, 128), np.float32), map_desc=md)
    ev = query_evidence(pm2, views2, _pose(0.0), K, None, (W, H), np.zeros(0, np.int64), model, **kw)
    assert target not in ev.rows and ev.n_unsupported >= 1
    off = DetectionModel.from_dict({**model.to_dict(), "support": None})
    ev2 = query_evidence(pm2, views2, _pose(0.0), K, None, (W, H), np.zeros(0, np.int64), off, **kw)
    assert target in ev2.rows[~ev2.detected] and ev2.n_unsupported == 0
    with pytest.raises(EvidenceError, match="support"):
        DetectionModel(support={"radius_px": 24.0})


def test_a_log_is_resumed_only_with_the_model_it_was_recorded_with(world, tmp_path):
    pmap, views = world
    EvidenceLog(tmp_path / "ev.jsonl", pmap, DetectionModel(p_miss=P_M, p_false=P_F, **INLIER)).close()
    EvidenceLog(tmp_path / "ev.jsonl", pmap, DetectionModel(p_miss=P_M, p_false=P_F, **INLIER)).close()  # same: fine
    with pytest.raises(EvidenceError, match="another detection model"):
        EvidenceLog(tmp_path / "ev.jsonl", pmap, DetectionModel(p_miss=0.5, p_false=P_F, **INLIER))
    with pytest.raises(EvidenceError, match="folds its records 'session'"):
        EvidenceLog(tmp_path / "ev.jsonl", pmap, DetectionModel(p_miss=P_M, p_false=P_F, **INLIER), fold="independent")


def test_a_log_killed_while_writing_its_header_starts_again(world, tmp_path):
    pmap, views = world
    log = tmp_path / "ev.jsonl"
    EvidenceLog(log, pmap, DetectionModel(**INLIER)).close()
    head = log.read_bytes()
    log.write_bytes(head[: len(head) // 2])  # killed inside the header's write
    again = EvidenceLog(log, pmap, DetectionModel(**INLIER))
    assert again.records == [] and log.read_bytes() == head


def test_session_fold_counts_correlated_looks_by_their_design_effect(world):
    """n looks of a session with correlation rho count as n / (1 + (n - 1) rho) independent ones:
    three equal misses at rho = 0.25 are two misses, at rho = 0 three, at rho = 1 one."""
    from presist.reloc.evidence import RecordFolder

    pmap, views = world
    pid = int(pmap.point_ids[3])
    for rho, n_eff in ((0.25, 2), (0.0, 3), (1.0, 1)):
        folder = RecordFolder(pmap.bank.copy(), pmap, "session", rho=rho)
        for j in range(3):
            folder.apply({"kind": "query", "image": f"m{j}", "session": "s1", "time": 1.2 * DAY, "localized": True,
                          "detected": [], "missed": [pid], "p_miss_detected": [], "p_miss_missed": [0.6],
                          "p_false": 0.2, "p_false_detected": [], "p_false_missed": [0.2]})
        want = pmap.bank.copy()
        for _ in range(n_eff):
            want.update(3, False, 1.2 * DAY, 0.6, 0.2)
        assert float(folder.bank.predict(3 * DAY, 3)) == pytest.approx(float(want.predict(3 * DAY, 3)), rel=1e-9), rho
    with pytest.raises(EvidenceError, match="rho"):
        RecordFolder(pmap.bank.copy(), pmap, "session", rho=1.5)


def test_online_session_fold_ends_where_the_batch_fold_does(world):
    """The evidence log's online fold (each record undoes and re-derives its session's observation)
    and ``fold_session_looks`` (the whole session at once) give the same filters: one rule, two
    schedules. Two sessions, mixed outcomes and rates, points looked at once, twice and thrice."""
    from presist.persistence.filter import fold_session_looks
    from presist.reloc.evidence.fold import RecordFolder

    pmap, _ = world
    ids = pmap.point_ids
    recs = [  # (session, time, detected ids, missed ids, P_M per detected / missed, P_F)
        ("s0", 1.0 * DAY, [ids[0], ids[1]], [ids[2]], [0.3, 0.4], [0.5], 0.05),
        ("s0", 1.01 * DAY, [ids[0]], [ids[1], ids[3]], [0.2], [0.6, 0.45], 0.1),
        ("s0", 1.02 * DAY, [], [ids[0], ids[1]], [], [0.35, 0.5], 0.08),
        ("s1", 3.0 * DAY, [ids[2]], [ids[0]], [0.25], [0.4], 0.05),
        ("s1", 3.01 * DAY, [ids[2], ids[0]], [], [0.3, 0.3], [], 0.07),
    ]
    rho = 0.3
    online = FilterBank(pmap.bank.k, pmap.bank.lam, pmap.bank.t0)
    folder = RecordFolder(online, pmap, "session", rho)
    for s, t, det, mis, pmd, pmm, pf in recs:
        folder.apply({"session": s, "time": t, "detected": [int(i) for i in det], "missed": [int(i) for i in mis],
                      "p_miss_detected": pmd, "p_miss_missed": pmm, "p_false": pf})
    batch = FilterBank(pmap.bank.k, pmap.bank.lam, pmap.bank.t0)
    for s in ("s0", "s1"):
        looks = [(i, True, t, p, pf) for ss, t, det, _, pmd, _, pf in recs if ss == s for i, p in zip(det, pmd)]
        looks += [(i, False, t, p, pf) for ss, t, _, mis, _, pmm, pf in recs if ss == s for i, p in zip(mis, pmm)]
        r, det, t, pm, pf = (np.array(c) for c in zip(*looks))
        u, tt, pme, pfe = fold_session_looks(pmap.rows_of(r), det, t, pm, pf, rho)
        batch.update(u, True, tt, pme, pfe)
    assert folder.n_folded > 0  # the online fold did undo and redo sessions
    np.testing.assert_allclose(online.predict_clamped(5 * DAY), batch.predict_clamped(5 * DAY), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(np.asarray(online.last_time), np.asarray(batch.last_time))
