"""presist.reloc.slam: iSAM2 with persistence-gated landmarks (hand-built graphs and the tiny store)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from presist.persistence.filter import FilterBank  # noqa: E402
from presist.reloc.slam import (  # noqa: E402
    Frame,
    GatedSmoother,
    PoseFactor,
    SlamError,
    SmootherConfig,
    cam_from_world,
    motion_factor,
    pose3,
    relative_pose,
)

DAY = 86400.0
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
ROOT = Path(__file__).resolve().parents[2]


def look_pose(center: np.ndarray, yaw_deg: float = 0.0) -> np.ndarray:
    """cam_from_world of a camera at ``center`` looking along +y (world z up), turned by yaw."""
    a = math.radians(yaw_deg)
    fwd = np.array([math.sin(a), math.cos(a), 0.0])
    right = np.array([math.cos(a), -math.sin(a), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, fwd])  # rows: camera axes in the world
    return np.hstack([R, (-R @ center)[:, None]])


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    Xc = X @ P[:, :3].T + P[:, 3]
    h = Xc @ K.T
    return h[:, :2] / h[:, 2:3]


def shelf(n: int = 16, seed: int = 0) -> np.ndarray:
    """Landmarks on a shelf face 3 m ahead of the origin (y = 3), spread in x and z."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-1.5, 1.5, n), 3.0 + rng.uniform(-0.3, 0.3, n), rng.uniform(-0.8, 0.8, n)], axis=1)


def centre_error(P: np.ndarray, Q: np.ndarray) -> float:
    c = lambda M: -M[:, :3].T @ M[:, 3]  # noqa: E731
    return float(np.linalg.norm(c(P) - c(Q)))


def bank_alive(n: int, short: list[int], lam_short: float = 0.2 * DAY) -> FilterBank:
    """Filters with t0 = 0: years for every landmark, ``lam_short`` (exponential) for ``short``."""
    lam = np.full(n, 10 * 365 * DAY)
    lam[short] = lam_short
    return FilterBank(np.ones(n), lam, 0.0)


# ----------------------------------------------------------------------------- the moved landmark


def test_moved_landmark_biases_the_pose_and_the_gate_removes_the_bias():
    X = shelf(12)
    P_true = look_pose(np.zeros(3))
    moved = [0, 1]
    X_now = X.copy()
    X_now[moved] += np.array([0.25, 0.0, 0.10])  # their objects now stand 27 cm away
    uv = project(P_true, X_now)  # what the camera sees: the moved objects where they are now
    # A weak pose prior (odometry): 1 m, 10 deg, off the truth by a few centimetres.
    prior_pose = look_pose(np.array([0.03, -0.02, 0.02]), 1.0)
    # Landmarks pinned at their map positions (the map session's information).
    conf = {"landmark_sigma_m": 0.001, "huber_px": 1000.0}

    def solve(gate: str, survival: FilterBank | None) -> tuple[np.ndarray, object]:
        sm = GatedSmoother(X, survival, {**conf, "gate": gate})
        u = sm.update(Frame(1.0 * DAY, np.arange(len(X)), uv, K, prior=PoseFactor(prior_pose, 10.0, 1.0)))
        for _ in range(3):
            sm.isam.update()
        return sm.poses()[0], u

    from presist.mapping.sim3 import Sim3
    from presist.reloc.slam import truth_residuals

    res = truth_residuals(np.arange(len(X)), uv, X, P_true, K, Sim3.identity())
    assert res[2:].max() < 1e-9 and res[moved].min() > 20  # the moved ones are tens of pixels off

    biased, u_all = solve("none", None)
    gated, u_gate = solve("remove", bank_alive(len(X), moved))
    assert u_all.n_gated == 0 and u_all.n_factors == len(X)
    assert u_gate.n_gated == len(moved) and u_gate.n_factors == len(X) - len(moved)
    err_all, err_gate = centre_error(biased, P_true), centre_error(gated, P_true)
    assert err_all > 0.01, err_all  # the departed landmarks pull the pose by over a centimetre
    assert err_gate < 1e-4, err_gate  # without them the pose is exact again
    # Noise scaling keeps them with the information S / sigma^2: S(1 day) = 0.1 -> weight 1/16.
    lam = np.r_[[DAY / math.log(10.0)] * 2, [3650 * DAY] * 10]
    scaled, u_scale = solve("scale", FilterBank(np.ones(len(X)), lam, 0.0))
    assert u_scale.n_gated == 0 and u_scale.n_factors == len(X)
    err_scale = centre_error(scaled, P_true)
    assert err_gate < err_scale < err_all / 3, (err_gate, err_scale, err_all)


# ----------------------------------------------------------------------------- removal, re-adding, batch


def _walk(gate: str, n_frames: int = 6):
    """A camera moving sideways along a shelf; landmark 3 is short-lived, gets removed, then detected
    again and re-added. Returns the smoother, its updates, the true poses."""
    rng = np.random.default_rng(1)
    X = shelf(20, seed=2)
    short = 3
    bank = FilterBank(np.ones(len(X)), np.r_[np.full(short, 3650 * DAY), [1.0 * DAY], np.full(len(X) - short - 1, 3650 * DAY)], 0.0)
    # Relinearize every variable that moves (the default 0.01 leaves Huber weights at older
    # linearization points): the comparison is then about the removal and re-adding alone.
    sm = GatedSmoother(X, bank, {"gate": gate, "landmark_sigma_m": 0.01, "relinearize_threshold": 1e-9})
    truth, updates = [], []
    times = (1.0 + 0.2 * np.arange(n_frames)) * DAY  # S(t) of landmark 3: 0.37, 0.30, 0.25-, ...
    for i, t in enumerate(times):
        P = look_pose(np.array([0.15 * i, 0.0, 0.0]), 2.0 * i)
        truth.append(P)
        uv = project(P, X) + rng.normal(0, 0.5, (len(X), 2))
        if i == 0:
            fr = Frame(t, np.arange(len(X)), uv, K, prior=PoseFactor(P, 1.0, 0.05))
        else:
            D = relative_pose(truth[i - 1], P)
            noisy = D.copy()
            noisy[:, 3] += rng.normal(0, 0.01, 3)
            fr = Frame(t, np.arange(len(X)), uv, K, odometry=PoseFactor(noisy, 1.0, 0.02))
        u = sm.update(fr)
        updates.append(u)
        if i == 2:
            # The evidence loop re-detects landmark 3 (an inlier with a confident detector).
            sm.observe(np.array([short]), np.array([True]), t, 0.05, 0.01)
    return sm, updates, truth, short


@pytest.mark.parametrize("gate", ["remove", "scale", "freeze"])
def test_removal_and_readding_match_a_batch_solve(gate):
    sm, updates, truth, short = _walk(gate)
    if gate == "freeze":
        assert [u.n_gated for u in updates] == [0, 0, 1, 0, 0, 0] and sum(u.n_removed for u in updates) == 0
    elif gate == "remove":
        removed_at = [u.index for u in updates if u.n_removed]
        readded_at = [u.index for u in updates if u.n_readded]
        assert removed_at == [2] and updates[2].n_gated == 1  # S(1.4 d) = 0.247 < 0.25
        assert readded_at == [3]  # the detection lifted it back above the threshold
        assert sm.lm.active[short]
    else:
        assert sum(u.n_reweighted for u in updates) >= 1 and sum(u.n_removed for u in updates) == 0
    # The factors in the smoother: landmark 3 has one prior (a fresh one after re-adding) and the
    # projections since; removed factors are gone from iSAM2's graph.
    graph = sm.factor_graph()
    lk = sm.landmark_key(short)
    mine = [graph.at(k) for k in range(graph.size()) if lk in list(graph.at(k).keys())]
    n_prior = sum(isinstance(f, gtsam.PriorFactorPoint3) for f in mine)
    n_proj = len(mine) - n_prior
    assert n_prior == 1
    assert n_proj == {"remove": len(updates) - 3, "scale": len(updates), "freeze": len(updates) - 1}[gate]
    # iSAM2 vs Levenberg-Marquardt on the same factors from a perturbed start.
    for _ in range(3):
        sm.isam.update()
    est = sm.estimate()
    init = gtsam.Values()
    rng = np.random.default_rng(5)
    for key in est.keys():
        sym = gtsam.Symbol(key)
        if chr(sym.chr()) == "x":
            init.insert(key, est.atPose3(key).retract(rng.normal(0, 0.01, 6)))
        else:
            init.insert(key, est.atPoint3(key) + rng.normal(0, 0.01, 3))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    batch = gtsam.LevenbergMarquardtOptimizer(graph, init, params).optimize()
    for i in range(sm.n_frames):
        a, b = cam_from_world(est.atPose3(sm.pose_key(i))), cam_from_world(batch.atPose3(sm.pose_key(i)))
        assert np.abs(a - b).max() < 1e-5, (i, np.abs(a - b).max())
    for r in sm.active_rows.tolist():
        assert np.abs(est.atPoint3(sm.landmark_key(r)) - batch.atPoint3(sm.landmark_key(r))).max() < 1e-5
    # and the smoothed trajectory is close to the truth (odometry + landmarks)
    assert max(centre_error(p, t) for p, t in zip(sm.poses(), truth)) < 0.02


def test_scale_levels_follow_the_survival():
    X = shelf(6)
    bank = FilterBank(np.ones(6), np.r_[[1.0 * DAY], np.full(5, 3650 * DAY)], 0.0)
    sm = GatedSmoother(X, bank, {"gate": "scale", "weight_step": 2.0, "min_weight": 0.05})
    P = look_pose(np.zeros(3))
    for i, t in enumerate([0.5 * DAY, 1.2 * DAY]):  # S = 0.61 -> level 1, then 0.30 -> level 2
        sm.update(Frame(t, np.arange(6), project(P, X), K, prior=PoseFactor(P, 1.0, 0.05)))
        want = 1 if i == 0 else 2
        assert sm.lm.level[0] == want
        assert sm.lm.level[1:].max() == 0
    graph = sm.factor_graph()
    lk = sm.landmark_key(0)
    sig = [f.noiseModel().noise().sigmas() for k in range(graph.size())
           if isinstance(f := graph.at(k), gtsam.GenericProjectionFactorCal3_S2) and lk in list(f.keys())]
    assert len(sig) == 2 and np.allclose(np.concatenate(sig), 2.0)  # sigma * sqrt(2^2) for both observations


# ----------------------------------------------------------------------------- errors and odometry


def test_bad_inputs_name_the_problem():
    X = shelf(4)
    with pytest.raises(SlamError, match="gate"):
        SmootherConfig(gate="drop")
    with pytest.raises(SlamError, match="needs a survival model"):
        GatedSmoother(X, None, {"gate": "remove"})
    with pytest.raises(SlamError, match="3 filters for 4 landmarks"):
        GatedSmoother(X, FilterBank(1.0, DAY, 0.0, n=3))
    sm = GatedSmoother(X, None, {"gate": "none"})
    P = look_pose(np.zeros(3))
    with pytest.raises(SlamError, match="odometry from the previous frame or a pose prior"):
        sm.update(Frame(0.0, np.arange(4), project(P, X), K))
    with pytest.raises(SlamError, match="give the first frame a prior"):
        sm.update(Frame(0.0, np.arange(4), project(P, X), K, odometry=PoseFactor(np.eye(4)[:3], 1.0, 0.1)))
    with pytest.raises(SlamError, match="landmark rows must be in 0..3"):
        sm.update(Frame(0.0, np.array([0, 9]), project(P, X)[:2], K, prior=PoseFactor(P, 1.0, 0.1)))
    with pytest.raises(SlamError, match="sigmas must be finite"):
        sm.update(Frame(0.0, np.arange(4), project(P, X), K, prior=PoseFactor(P, 0.0, 0.1)))
    with pytest.raises(SlamError, match="takes no evidence"):
        sm.observe(np.array([0]), np.array([True]), 0.0, 0.1, 0.1)


def test_pose_conversions_and_motion_factor():
    P = look_pose(np.array([1.0, 2.0, 1.5]), 30.0)
    assert np.allclose(cam_from_world(pose3(P)), P)
    Q = look_pose(np.array([1.3, 2.4, 1.5]), 40.0)
    D = relative_pose(P, Q)  # prev_from_cur
    # The GTSAM between of the two world_from_cam poses is the same motion.
    assert np.allclose(pose3(P).between(pose3(Q)).matrix()[:3], D, atol=1e-12)

    from presist.mapping.odometry import OdometryPose

    a, b = OdometryPose("a", P, 0.05, 1.0), OdometryPose("b", Q, 0.05, 1.0)
    f = motion_factor(a, b)
    s = f.sigmas()
    assert np.allclose(s[:3], math.radians(math.sqrt(2.0)))
    assert np.allclose(s[3:], math.sqrt(2 * 0.05 ** 2 + (math.radians(1.0) * 0.5) ** 2))  # moved 0.5 m


def test_derived_odometry_is_per_session_and_the_file_wins(tmp_path):
    from presist.mapping.dataset import ImageRecord
    from presist.mapping.odometry import OdometryPose, write_odometry
    from presist.reloc.slam import frame_odometry

    class DS:  # the two fields frame_odometry reads
        root = tmp_path

    ims = [ImageRecord(f"{s}/{i}.jpg", s, float(i), "cam0", "query", look_pose(np.array([0.1 * i, 0, 0])))
           for s in ("d1", "d2") for i in range(3)]
    odo, counts = frame_odometry(DS(), ims, seed=0)
    assert counts == {"from_file": 0, "derived": 6}
    again, _ = frame_odometry(DS(), [im for im in ims if im.session == "d2"], seed=0)
    assert all(np.array_equal(odo[n].cam_from_world, again[n].cam_from_world) for n in again)  # independent of d1
    other, _ = frame_odometry(DS(), ims, seed=1)
    assert not np.allclose(odo["d1/0.jpg"].cam_from_world, other["d1/0.jpg"].cam_from_world)
    err = [centre_error(odo[im.name].cam_from_world, im.cam_from_world) for im in ims]
    assert 0 < max(err) < 0.3  # 5 cm per axis
    write_odometry(tmp_path, [OdometryPose("d1/0.jpg", ims[0].cam_from_world, 0.01, 0.5)])
    odo2, counts2 = frame_odometry(DS(), ims, seed=0)
    assert counts2 == {"from_file": 1, "derived": 5}
    assert np.allclose(odo2["d1/0.jpg"].cam_from_world, ims[0].cam_from_world, atol=1e-8)


# ----------------------------------------------------------------------------- the tiny store end to end


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.tiny_map import tiny_map

    return tiny_map(tmp_path_factory)


def test_tiny_store_walks_and_the_truth_gate(tiny, tmp_path):
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.evidence import point_truth
    from presist.reloc.slam import VARIANTS, frame_odometry, observe_frames, run_walks, session_factors, walk_images

    ds_dir, _, map_dir = tiny
    pmap, ds = PersistentMap.load(map_dir), load(ds_dir)
    images = walk_images(pmap, ds)
    assert [im.role for im in images] == ["query"] * len(images) and len(images) == 6
    frames = observe_frames(pmap, ds, images)
    assert all(fo.localized for fo in frames)
    odo, _ = frame_odometry(ds, images, 0)
    factors = session_factors([im.name for im in images], [im.session for im in images], odo)
    assert [p is not None for _, p in factors] == [True, False, False, True, False, False]
    truth = point_truth(pmap, ds)
    run = run_walks(pmap, frames, factors, VARIANTS["truth"], truth=truth)
    for fo, u in zip(frames, run.updates):
        rows = np.unique(fo.rows)
        assert u.n_gated == int((~truth.present(float(fo.image.time))[rows]).sum())
    assert np.isfinite(run.t_err_online).all() and np.nanmax(run.t_err_online) < 0.5
    ev = run_walks(pmap, frames, factors, VARIANTS["evidence"], truth=truth)
    assert ev.counts["evidence_observations"] > 0 and (ev.evidence_s > 0).all()


def test_slam_store_script_writes_its_run_file(tiny, tmp_path):
    sys.path.insert(0, str(ROOT / "scripts"))
    import slam_store

    ds_dir, _, map_dir = tiny
    out = tmp_path / "slam.json"
    assert slam_store.main([str(ds_dir), str(map_dir), "--variants", "all,prior,truth", "--seeds", "0", "1",
                            "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert list(doc["variants"]) == ["all", "prior", "truth"] and doc["n_frames"] == 6 and doc["seeds"] == [0, 1]
    for name, row in doc["variants"].items():
        assert row["ate_online_m"]["mean"] < 0.5 and len(row["per_seed"]) == 2
        assert row["update_ms"]["mean"] > 0
    all_gain = doc["variants"]["all"]["gain_vs_all_m"]["ate_online_m"]
    assert all_gain["mean"] == 0.0 and all_gain["std"] == 0.0  # paired with itself
    assert set(doc["variants"]["prior"]["share_of_bound"]) == {"ate_online_m", "ate_final_m"}
    assert "--variants all,prior,truth" in doc["run"]["command"]
    assert "| `truth` |" in slam_store.markdown(doc)
    with pytest.raises(SystemExit):
        slam_store.main([str(ds_dir), str(map_dir), "--variants", "all,nope"])
    assert slam_store.main([str(ds_dir), str(map_dir), "--sessions", "day9_am"]) == 2


def test_slam_store_days_table_bins_a_long_run_by_week():
    sys.path.insert(0, str(ROOT / "scripts"))
    import slam_store

    assert slam_store.day_bins(["1", "2", "3"]) == [["1"], ["2"], ["3"]]
    days = [str(d) for d in range(1, 30)]
    bins = slam_store.day_bins(days)
    assert [d for b in bins for d in b] == days and len(bins) == 5 and max(map(len, bins)) <= 7
    row = {"per_day_online_m": {d: 0.01 for d in days}, "per_day_spread_online_m": {"std": 0.0, "min": 0.01, "max": 0.01}}
    table = slam_store.markdown_days({"days": days, "variants": {"all": row}})
    assert "| days 1–6 |" in table and "| `all` | 1.00 | 1.00 |" in table


def test_slam_store_scale_vs_remove_table():
    sys.path.insert(0, str(ROOT / "scripts"))
    import slam_store

    def row(on, fin):
        return {"ate_online_m": {"mean": on}, "ate_final_m": {"mean": fin}}

    doc = {"days": ["1", "2"], "variants": {"prior": row(0.02, 0.02), "prior-scale": row(0.01, 0.03),
                                            "evidence": row(0.02, 0.02)}}  # no evidence-scale: no row
    table = slam_store.markdown_scale_vs_remove([("run", doc)])
    assert "| run (days 1, 2) | `prior` | 2.000 / 1.000 | 2.000 / 3.000 | +1.000 / -1.000 |" in table
    assert "`evidence`" not in table and "in 1 of 2 comparisons" in table
