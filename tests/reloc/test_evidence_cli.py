"""The evidence commands end to end on the tiny synthetic store: localize --update, update, eval-map, calibrate."""
from __future__ import annotations

import json

import numpy as np
import pytest

from presist.reloc.cli import main


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from presist.mapping import synth
    from presist.mapping.build import build_map
    from presist.mapping.dataset import load
    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)
    root = tmp_path_factory.mktemp("tiny_ev")
    ds_dir = synth.generate(root / "store", preset="tiny", seed=0)
    assert main(["priors", "table", str(ds_dir), "--out", str(root / "priors.jsonl")]) == 0
    build_map(ds_dir, root / "map", root / "priors.jsonl", {"sfm": {"seed": 0}}, log=lambda s: None)
    log = root / "ev.jsonl"
    res = root / "res.jsonl"
    assert main(["localize", str(root / "map"), str(ds_dir), "--out", str(res), "--update", "--evidence", str(log),
                 "--feature-cache", str(root / "feat")]) == 0
    return root, ds_dir, load(ds_dir), log, res


def test_localize_update_logs_one_record_per_query_in_time_order(tiny):
    root, ds_dir, ds, log, res = tiny
    from presist.reloc.evidence import read_log

    contents = read_log(log)
    queries = sorted(ds.by_role("query"), key=lambda im: (im.time, im.name))
    assert [r["image"] for r in contents.records] == [im.name for im in queries]
    rows = [json.loads(x) for x in res.read_text().splitlines()]
    assert {r["method"] for r in rows} == {"prune@0.25+evidence"}
    localized = [r for r in contents.records if r["localized"]]
    assert localized and all(r["detected"] and not set(r["detected"]) & set(r["missed"]) for r in localized)
    # A rerun resumes: nothing is localized or logged again.
    size = log.stat().st_size
    assert main(["localize", str(root / "map"), str(ds_dir), "--out", str(res), "--update", "--evidence", str(log)]) == 0
    assert log.stat().st_size == size


def test_update_bakes_the_replay_and_refuses_the_same_log_twice(tiny, capsys):
    root, ds_dir, ds, log, res = tiny
    from presist.mapping import PersistentMap
    from presist.reloc.evidence import replay

    assert main(["update", str(root / "map"), "--evidence", str(log), "--out", str(root / "map2")]) == 0
    pmap = PersistentMap.load(root / "map")
    baked = PersistentMap.load(root / "map2")
    want = replay(pmap, log).to_arrays()
    for k, v in baked.bank.to_arrays().items():
        np.testing.assert_array_equal(v, want[k], err_msg=k)
    assert int(baked.bank.n_obs.sum()) > int(pmap.bank.n_obs.sum())
    assert main(["eval-map", str(root / "map2"), str(ds_dir), "--evidence", str(log), "--out", str(root / "e2")]) == 2
    assert "already holds" in capsys.readouterr().err


def test_eval_map_reports_prior_and_evidence_per_day(tiny):
    root, ds_dir, ds, log, res = tiny
    out = root / "eval"
    assert main(["eval-map", str(root / "map"), str(ds_dir), "--evidence", str(log), "--out", str(out)]) == 0
    doc = json.loads((out / "eval_map.json").read_text())
    assert doc["prior"]["n"] == doc["evidence"]["n"] > 0
    assert [d["day"] for d in doc["per_day"]] == [1, 3]
    assert sum(d["prior"]["n"] for d in doc["per_day"]) == doc["prior"]["n"]
    assert 0 <= doc["evidence"]["mae"] <= 1 and (out / "eval_map.md").read_text().startswith("| day |")


def test_existence_prunes_exactly_the_departed_points(tiny):
    root, ds_dir, ds, log, res = tiny
    from presist.mapping import PersistentMap
    from presist.reloc.evidence import existence_map, point_truth

    pmap = PersistentMap.load(root / "map")
    truth = point_truth(pmap, ds)
    assert truth.on_track.any() and np.isinf(truth.removed[~truth.on_track]).all()
    t = max(im.time for im in ds.by_role("query"))
    ex = existence_map(pmap, ds)
    s = ex.bank.predict_clamped(t, np.arange(len(pmap)))
    assert set(np.unique(s)) <= {0.0, 1.0}
    np.testing.assert_array_equal(s == 0, truth.removed <= t)
    assert (s == 0).any()  # something has left by day 3 on the tiny store


def test_calibrate_writes_a_model_the_map_then_uses(tiny):
    root, ds_dir, ds, log, res = tiny
    from presist.mapping import PersistentMap
    from presist.reloc.evidence import DetectionModel

    import shutil

    shutil.copytree(root / "map", root / "map_cal")
    out = root / "model.json"
    assert main(["calibrate", str(root / "map_cal"), str(ds_dir), "--out", str(out), "--write-map",
                 "--feature-cache", str(root / "feat")]) == 0
    model = DetectionModel.load(out)
    assert np.asarray(model.p_miss).shape == (3, 3) and 0 < model.p_false < 1
    assert model.counts["visible_present"] and model.counts["queries"] > 0
    # The default detector is the graded one: outcome shares of present and departed points per bin.
    assert model.detector == "graded"
    po = {k: np.asarray(v) for k, v in model.p_outcome.items()}
    assert po["present"].shape == (model.n_outcomes, 3, 3) and np.allclose(po["present"].sum(0), 1.0, atol=0.01)
    assert DetectionModel.of_map(PersistentMap.load(root / "map_cal")) == model
    # the correlation of consecutive looks within a session, which the log's session fold uses
    assert model.session_rho is None or 0.0 <= model.session_rho <= 1.0
    assert model.counts["session_rho_pairs"] >= 0
    assert model.offset_edges == DetectionModel().offset_edges  # the built-in model's offset bins
    # Other offset bins (or none): the outcome tables follow them.
    for arg, edges in (("1.5", [1.5]), ("", [])):
        out2 = root / f"model_{len(edges)}.json"
        assert main(["calibrate", str(root / "map"), str(ds_dir), "--out", str(out2), "--offset-edges", arg,
                     "--feature-cache", str(root / "feat")]) == 0
        m2 = DetectionModel.load(out2)
        assert m2.offset_edges == edges and m2.n_outcomes == (len(m2.distance_edges) + 2) * (len(edges) + 1) + 1
        assert np.asarray(m2.p_outcome["departed"]).shape == (m2.n_outcomes, 3, 3)
    assert main(["calibrate", str(root / "map"), str(ds_dir), "--offset-edges", "2,1",
                 "--feature-cache", str(root / "feat")]) == 2


def test_evidence_options_are_checked(tiny, capsys):
    root, ds_dir, ds, log, res = tiny
    assert main(["localize", str(root / "map"), str(ds_dir), "--out", str(root / "r.jsonl"), "--evidence", str(log)]) == 2
    assert "--update" in capsys.readouterr().err
    assert main(["localize", str(root / "map"), str(ds_dir), "--out", str(root / "r.jsonl"), "--update"]) == 2
    assert "--evidence" in capsys.readouterr().err


def test_calibrate_self_fits_the_outcome_tables_from_the_maps_own_log(tiny, capsys):
    root, ds_dir, ds, log, res = tiny
    from presist.reloc.evidence import DetectionModel

    out = root / "self_model.json"
    assert main(["calibrate", "--self", str(root / "map"), "--evidence", str(log), "--out", str(out)]) == 0
    assert "EM over" in capsys.readouterr().out
    m = DetectionModel.load(out)
    base = DetectionModel()
    assert m.detector == "graded" and "self-calibrated" in m.source and m.counts["em"]["looks"] > 0
    assert m.support == base.support and m.offset_edges == base.offset_edges
    po = {k: np.asarray(v) for k, v in m.p_outcome.items()}
    assert np.allclose(po["present"].sum(0), 1.0, atol=0.01) and np.allclose(po["departed"].sum(0), 1.0, atol=0.01)
    # the self-calibrated model runs the loop like any other
    assert main(["localize", str(root / "map"), str(ds_dir), "--out", str(root / "r_self.jsonl"), "--update",
                 "--evidence", str(root / "ev_self.jsonl"), "--detection-model", str(out),
                 "--feature-cache", str(root / "feat")]) == 0
    # --self takes a log, not a dataset
    assert main(["calibrate", "--self", str(root / "map"), str(ds_dir), "--evidence", str(log)]) == 2
    assert "--self" in capsys.readouterr().err
    assert main(["calibrate", str(root / "map")]) == 2
    assert "DATASET" in capsys.readouterr().err
