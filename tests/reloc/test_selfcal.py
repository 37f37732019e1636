"""Self-calibration by EM over an evidence log: the E-step is the persistence filter's posterior,
and on a log simulated from known outcome tables EM recovers them (and its points' states)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from presist.mapping.persistent_map import PersistentMap
from presist.persistence.filter import FilterBank
from presist.persistence.weibull import weibull_from_quantiles
from presist.reloc.evidence import DetectionModel, EvidenceError, EvidenceLog
from presist.reloc.evidence.selfcal import e_step, self_calibrate

DAY = 86400.0
PRESENT = np.array([0.45, 0.25, 0.1, 0.1, 0.1])  # inlier, d < 0.3, [0.3, 0.6), >= 0.6, no keypoint
DEPARTED = np.array([0.03, 0.05, 0.12, 0.4, 0.4])


def _model(present, departed) -> DetectionModel:
    tab = lambda v: [[[float(x)] * 3 for _ in range(3)] for x in v]  # noqa: E731
    return DetectionModel(detector="graded", distance_edges=[0.3, 0.6], offset_edges=[], support=None,
                          p_outcome={"present": tab(present), "departed": tab(departed)})


def test_e_step_is_the_filter_posterior():
    """gamma of a point's last look = the persistence filter's belief at that look, given all looks."""
    rng = np.random.default_rng(0)
    k, lam = weibull_from_quantiles(np.array([2 * DAY]), np.array([9 * DAY]))
    t = np.sort(rng.uniform(0.5, 8, 7)) * DAY
    l1, l0 = rng.uniform(0.05, 0.9, 7), rng.uniform(0.05, 0.9, 7)
    bank = FilterBank(k, lam, 0.0)
    for tj, a, b in zip(t, l1, l0):
        bank.update(0, True, tj, 1 - a, b)  # a detection with P_M = 1 - L1, P_F = L0 is the look (L1, L0)
    s = np.exp(-((t / lam[0]) ** k[0]))
    gamma, ll = e_step(np.log(s), np.array([0]), np.array([7]), np.log(l1), np.log(l0))
    assert gamma[-1] == pytest.approx(float(bank.predict(t[-1], 0)), rel=1e-9)
    assert ll[0] == pytest.approx(float(bank.log_evidence[0]), rel=1e-9)
    assert np.all(np.diff(gamma) <= 1e-12)  # there at a later look implies there at the earlier ones


def _world(n: int):
    import pycolmap

    q25, q75 = np.full(n, 3.0 * DAY), np.full(n, 12.0 * DAY)
    k, lam = weibull_from_quantiles(q25, q75)
    bank = FilterBank(k, lam, 0.0)
    return PersistentMap(root=None, reconstruction=pycolmap.Reconstruction(), point_ids=np.arange(n), xyz=np.zeros((n, 3)),
                         q25=q25, q75=q75, k=bank.k, lam=bank.lam, t0=bank.t0, votes=np.ones(n, np.int32), bank=bank,
                         descriptors=None)


def _simulated_log(path, pmap, truth_model, start_model, rng, days=10, p_look=0.8):
    """Looks at every point once per daily session, outcomes drawn from the true tables given the
    point's true state (departure times drawn from the map's prior)."""
    n = len(pmap.point_ids)
    T = pmap.lam * rng.weibull(pmap.k)  # departure times from the prior
    log = EvidenceLog(path, pmap, start_model)
    p1 = np.asarray(truth_model.p_outcome["present"])[:, 0, 0]
    p0 = np.asarray(truth_model.p_outcome["departed"])[:, 0, 0]
    for d in range(1, days + 1):
        t = d * DAY
        rows = np.flatnonzero(rng.random(n) < p_look)
        present = T[rows] > t
        out = np.where(present, rng.choice(5, rows.size, p=p1), rng.choice(5, rows.size, p=p0))
        det = out <= 1  # how it was recorded does not matter to EM: outcome and bin do
        ids = pmap.point_ids[rows]
        rec = {"kind": "query", "image": f"q{d}", "session": f"s{d}", "time": t, "localized": True,
               "detected": ids[det].tolist(), "missed": ids[~det].tolist(),
               "p_miss_detected": [0.5] * int(det.sum()), "p_miss_missed": [0.5] * int((~det).sum()), "p_false": 0.1,
               "outcome_detected": out[det].tolist(), "outcome_missed": out[~det].tolist(),
               "bin_detected": [0] * int(det.sum()), "bin_missed": [0] * int((~det).sum())}
        log.append(rec)
    log.close()
    return T


def test_em_recovers_the_outcome_tables_of_a_simulated_log(tmp_path):
    rng = np.random.default_rng(1)
    pmap = _world(3000)
    truth = _model(PRESENT, DEPARTED)
    start = _model([0.3, 0.2, 0.2, 0.15, 0.15], [0.1, 0.1, 0.2, 0.3, 0.3])  # far from the truth
    T = _simulated_log(tmp_path / "ev.jsonl", pmap, truth, start, rng)
    got = self_calibrate(pmap, tmp_path / "ev.jsonl", min_count=50)
    p1 = np.asarray(got.p_outcome["present"])[:, 0, 0]
    p0 = np.asarray(got.p_outcome["departed"])[:, 0, 0]
    np.testing.assert_allclose(p1, PRESENT, atol=0.02)
    np.testing.assert_allclose(p0, DEPARTED, atol=0.03)
    s0 = np.asarray(start.p_outcome["departed"])[:, 0, 0]
    assert np.abs(p0 - DEPARTED).max() < 0.3 * np.abs(s0 - DEPARTED).max()  # it moved, towards the truth
    em = got.counts["em"]
    gone = float((T <= 10 * DAY).sum())
    assert em["points_departed"] == pytest.approx(gone, rel=0.1)
    assert "self-calibrated" in got.source and got.detector == "graded"


def test_self_calibration_needs_outcomes_and_a_graded_log(tmp_path):
    pmap = _world(20)
    log = tmp_path / "ev.jsonl"
    EvidenceLog(log, pmap, _model(PRESENT, DEPARTED)).close()
    lines = log.read_text().splitlines()
    rec = {"kind": "query", "image": "q", "session": "s", "time": DAY, "localized": True, "detected": [1], "missed": [],
           "p_miss_detected": [0.5], "p_miss_missed": [], "p_false": 0.1}
    log.write_text("\n".join([lines[0], json.dumps(rec)]) + "\n")
    with pytest.raises(EvidenceError, match="no outcome/bin"):
        self_calibrate(pmap, log)
    inl = tmp_path / "inl.jsonl"
    EvidenceLog(inl, pmap, DetectionModel(detector="inlier")).close()
    with pytest.raises(EvidenceError, match="graded"):
        self_calibrate(pmap, inl)


def test_the_hazard_scale_is_fitted_when_the_maps_prior_is_wrong(tmp_path):
    """Looks simulated with departures 5x as fast as the map's prior says: with the prior as is EM
    explains too few departures; fitting one hazard factor finds about 5^k and the true tables."""
    rng = np.random.default_rng(3)
    pmap = _world(3000)
    truth = _model(PRESENT, DEPARTED)
    fast = _world(3000)
    fast.bank = FilterBank(pmap.bank.k, pmap.bank.lam / 5.0, 0.0)  # the world's true law
    fast.lam = fast.bank.lam
    T = _simulated_log(tmp_path / "ev.jsonl", fast, truth, truth, rng)
    got = self_calibrate(pmap, tmp_path / "ev.jsonl", fit_hazard=True)
    em = got.counts["em"]
    assert em["hazard_scale"] == pytest.approx(5.0 ** float(pmap.bank.k[0]), rel=0.3)
    assert em["points_departed"] == pytest.approx(float((T <= 10 * DAY).sum()), rel=0.15)
    np.testing.assert_allclose(np.asarray(got.p_outcome["departed"])[:, 0, 0], DEPARTED, atol=0.03)
    plain = self_calibrate(pmap, tmp_path / "ev.jsonl")
    assert plain.counts["em"]["points_departed"] < em["points_departed"]
