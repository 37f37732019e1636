"""ExMaps' score (reloc.exmaps), its live-model update (reloc.exmaps_update), PROSAC in the
localizer, and the two robustness rules (prune min_kept, retry_unpruned)."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from presist.mapping.dataset import ImageRecord
from presist.reloc.exmaps import ExMapsConfig, ExMapsError, ExMapsObservations, exmaps_observations
from presist.reloc.exmaps_update import ExMapsUpdater, read_live_log
from presist.reloc.localize import LocalizeConfig, LocalizeError, Localizer

from .test_localize import DAY, K, scene  # noqa: F401  (the synthetic map: 300 static + 300 moved points)


def test_score_is_the_sum_of_decayed_observations():
    obs = ExMapsObservations(3)
    obs.set_map(np.array([0, 0, 1]), np.array([0.0, 0.0, 0.0]))
    s = obs.score(2 * DAY, t_half_s=DAY)
    assert s.tolist() == pytest.approx([0.5, 0.25, 0.0])  # two observations of point 0, one of point 1, two days old
    assert obs.add(np.array([2, 2]), 1 * DAY, "q1.png")  # a query's inliers: point 2 once (unique rows)
    assert not obs.add(np.array([2]), 1 * DAY, "q1.png")  # the same image counts once
    assert obs.score(2 * DAY, t_half_s=DAY).tolist() == pytest.approx([0.5, 0.25, 0.5])
    # An update counts only for queries after it: a query redone after a kill sees what it saw.
    assert obs.score(1 * DAY, t_half_s=DAY)[2] == 0.0
    assert obs.score(4 * DAY, np.array([2, 0]), t_half_s=2 * DAY).tolist() == pytest.approx([2 ** -1.5, 0.5])


def test_score_errors_name_the_problem():
    obs = ExMapsObservations(2)
    with pytest.raises(ExMapsError, match="ensure_map"):
        obs.score(0.0)
    with pytest.raises(ExMapsError, match="outside"):
        obs.set_map(np.array([5]), np.array([0.0]))
    with pytest.raises(ExMapsError, match="half-life"):
        ExMapsConfig(t_half_days=0)


def _with_observations(pmap, n_static):
    """A copy of the scene's map whose static points were seen 5 times at day 0, the moved ones once."""
    pm = copy.copy(pmap)
    pm.bank = copy.deepcopy(pmap.bank)
    object.__setattr__(pm, "_exmaps_cache", None)  # its own observations, not a copy's
    n = len(pm.point_ids)
    rows = np.r_[np.repeat(np.arange(n_static), 5), np.arange(n_static, n)]
    exmaps_observations(pm).set_map(rows, np.zeros(len(rows)))
    return pm


def _loc(pmap, im, kp, qdesc, **conf):
    return Localizer(pmap, LocalizeConfig(**conf)).localize_features(im, kp, qdesc, K, None, (640, 480))


def test_prosac_ordered_by_survival_or_exmaps_cuts_iterations(scene):  # noqa: F811
    pmap, kp, qdesc, im, _, n_static = scene
    pm = _with_observations(pmap, n_static)
    base = _loc(pm, im, kp, qdesc, prune={"enabled": False}, seed=1)
    surv = _loc(pm, im, kp, qdesc, prune={"enabled": False}, seed=1, ransac={"sampler": "prosac"})
    exm = _loc(pm, im, kp, qdesc, prune={"enabled": False}, seed=1, ransac={"sampler": "prosac"}, quality="exmaps")
    both = _loc(pm, im, kp, qdesc, prune={"threshold": 0.25}, seed=1, ransac={"sampler": "prosac"}, quality="both")
    assert (base.method, surv.method, exm.method, both.method) == ("none", "none+prosac", "exmaps",
                                                                   "prune@0.25+prosac[both]")
    for r in (surv, exm):
        # Same correspondences, nothing pruned; the static points come first. The subset rule may end
        # the loop only on termination lengths >= 100 the sampler has reached (~100 samples here,
        # reloc.prosac), and uniform RANSAC needs fewer here, so PROSAC stops by the rule on all 600:
        # never later than uniform, on the same pose.
        assert r.n_kept == base.n_kept == 600 and r.success
        assert r.iterations <= base.iterations
        assert abs(r.n_inliers - base.n_inliers) <= 5
        assert r.ransac_info["sampler"] == "prosac" and r.row()["ransac_info"]["quality"] in ("survival", "exmaps")
    assert both.n_kept == n_static and both.success
    assert "ransac_info" not in base.row()  # uniform RANSAC rows keep their fields


def test_exmaps_quality_needs_the_map_observations(scene):  # noqa: F811
    pmap, kp, qdesc, im, _, _ = scene
    pm = copy.copy(pmap)  # no observations set (the scene's reconstruction has no tracks)
    object.__setattr__(pm, "_exmaps_cache", None)
    with pytest.raises(LocalizeError, match="observation times"):
        _loc(pm, im, kp, qdesc, prune={"enabled": False}, ransac={"sampler": "prosac"}, quality="exmaps")


def test_default_config_keeps_its_config_id_fields():
    d = LocalizeConfig().to_dict()
    assert set(d) == {"name", "estimator", "seed", "prune", "match", "ransac", "sift"}
    assert "sampler" not in d["ransac"] and "min_kept" not in d["prune"]
    p = LocalizeConfig(ransac={"sampler": "prosac"}, quality="exmaps").to_dict()
    assert p["ransac"]["sampler"] == "prosac" and p["quality"] == "exmaps" and p["exmaps"]["t_half_days"] == 1.0
    with pytest.raises(LocalizeError, match="quality"):
        LocalizeConfig(quality="lowe")
    with pytest.raises(LocalizeError, match="estimator 'opencv'"):
        LocalizeConfig(estimator="opencv", ransac={"sampler": "prosac"})


def test_too_few_survivors_order_instead_of_removing(scene):  # noqa: F811
    pmap, kp, qdesc, im, _, n_static = scene
    pruned = _loc(pmap, im, kp, qdesc, prune={"threshold": 0.25, "before_matching": False}, seed=1)
    kept = _loc(pmap, im, kp, qdesc, prune={"threshold": 0.25, "before_matching": False, "min_kept": 400}, seed=1)
    before = _loc(pmap, im, kp, qdesc, prune={"threshold": 0.25, "before_matching": True, "min_kept": 400}, seed=1)
    assert pruned.n_kept == n_static and "prune_fallback" not in pruned.ransac_info
    for r in (kept, before):  # 300 survivors < 400: every match goes to PROSAC, ordered by S(t)
        assert r.n_kept == 600 and r.ransac_info["prune_fallback"] == {"survivors": n_static, "n": 600}
        assert r.ransac_info["sampler"] == "prosac" and r.success
    assert before.time_match_s > 0  # before matching: the unpruned matches needed a second search


def test_retry_unpruned_when_pruning_leaves_nothing(scene):  # noqa: F811
    pmap, kp, qdesc, im, _, _ = scene
    # At threshold 1.0 no point survives: no pose; the retry on every match finds it.
    none = _loc(pmap, im, kp, qdesc, prune={"threshold": 1.0, "before_matching": False}, seed=1)
    retry = _loc(pmap, im, kp, qdesc, prune={"threshold": 1.0, "before_matching": False}, seed=1, retry_unpruned=True)
    assert not none.success and none.n_kept == 0
    assert retry.success and retry.n_kept == 600
    info = retry.ransac_info["retry"]
    assert info["kept"] == "unpruned" and info["inliers"][0] == 0
    assert retry.ransac.iterations == sum(i or 0 for i in info["iterations"])


def _queries(im, n):
    return [ImageRecord(f"q{i}.png", "s", im.time + i * 3600.0, im.camera, "query", im.cam_from_world) for i in range(n)]


def test_live_model_log_replays_and_resumes(scene, tmp_path):  # noqa: F811
    pmap, kp, qdesc, im, _, n_static = scene
    log = tmp_path / "exmaps.jsonl"
    conf = {"prune": {"enabled": False}, "seed": 1, "ransac": {"sampler": "prosac"}, "quality": "exmaps"}

    def run(pm, queries, upd):
        out = []
        for q in queries:
            res = Localizer(pm, LocalizeConfig(**conf)).localize_features(q, kp, qdesc, K, None, (640, 480))
            upd.after_query(res, None)
            out.append(res)
        return out

    pm1 = _with_observations(pmap, n_static)
    qs = _queries(im, 3)
    full = run(pm1, qs, ExMapsUpdater(pm1, log))
    recs = read_live_log(log)[1]
    assert [r["image"] for r in recs] == ["q0.png", "q1.png", "q2.png"]
    assert all(len(r["point3D_ids"]) == len(np.unique(res.inlier_rows)) > 0 for r, res in zip(recs, full))
    # Resume: a fresh map object, the log cut after the second record plus a torn third line.
    lines = log.read_bytes().split(b"\n")
    log.write_bytes(b"\n".join(lines[:3]) + b"\n" + lines[3][:20])
    pm2 = _with_observations(pmap, n_static)
    upd = ExMapsUpdater(pm2, log)
    assert upd.done == {"q0.png", "q1.png"} and exmaps_observations(pm2).n_updates == 2
    again = run(pm2, qs, upd)
    # Redone queries see only the updates older than themselves: the same results as uninterrupted.
    for a, b in zip(full, again):
        assert a.n_inliers == b.n_inliers and a.iterations == b.iterations
        assert np.array_equal(a.cam_from_map, b.cam_from_map)
    assert [json.loads(x)["image"] for x in log.read_text().splitlines()[1:]] == ["q0.png", "q1.png", "q2.png"]


def test_live_model_log_of_another_map_is_refused(scene, tmp_path):  # noqa: F811
    pmap, *_ = scene
    log = tmp_path / "x.jsonl"
    ExMapsUpdater(pmap, log)
    other = copy.copy(pmap)
    other.point_ids = pmap.point_ids + 1
    with pytest.raises(ExMapsError, match="another map"):
        ExMapsUpdater(other, log)
    (tmp_path / "y.jsonl").write_text('{"format": "presist.evidence"}\n')
    with pytest.raises(ExMapsError, match="not a presist ExMaps"):
        ExMapsUpdater(pmap, tmp_path / "y.jsonl")
