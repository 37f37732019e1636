"""`presist sweep`: one localization per threshold (+ the unpruned baseline) into sweep.json / .md / .png,
with the numbers of `presist report`, resumed on a rerun; and ExMaps' live model through
`presist localize --sampler prosac --quality exmaps --update` on a real map."""
from __future__ import annotations

import json
import re

import pytest

from presist.reloc import cli
from presist.reloc.summary import read_results, summarize
from tests.tiny_map import tiny_map


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_map(tmp_path_factory)


def test_sweep_writes_one_row_per_threshold(tiny, tmp_path, capsys):
    ds, _, mapdir = tiny
    out = tmp_path / "sweep"
    assert cli.main(["sweep", str(mapdir), str(ds), "--thresholds", "0.5,0.1", "--out", str(out)]) == 0
    doc = json.loads((out / "sweep.json").read_text())
    assert [r["threshold"] for r in doc["rows"]] == [None, 0.1, 0.5]  # baseline first, thresholds sorted
    assert [r["method"] for r in doc["rows"]] == ["none", "prune@0.1", "prune@0.5"]
    kept = [r["n_kept"] for r in doc["rows"]]
    assert kept[0] >= kept[1] >= kept[2]  # a higher threshold never keeps more
    # The numbers are presist report's, from the results files the sweep wrote.
    methods = summarize(read_results(doc["results"]))["methods"]
    for r in doc["rows"]:
        assert r["inlier_ratio"] == methods[r["method"]]["inlier_ratio"]
        assert r["iterations_gmean"] == methods[r["method"]]["iterations_gmean"]
    assert (out / "sweep.png").stat().st_size > 0 and "| 0.1 |" in (out / "sweep.md").read_text()
    assert (out / "query_features").is_dir()  # SIFT once, for every threshold
    # A rerun resumes: every results line is reused (no new lines, same config ids).
    before = {p.name: p.read_text() for p in (out / "results").glob("*.jsonl")}
    assert cli.main(["sweep", str(mapdir), str(ds), "--thresholds", "0.1,0.5", "--out", str(out)]) == 0
    assert {p.name: p.read_text() for p in (out / "results").glob("*.jsonl")} == before
    capsys.readouterr()


@pytest.mark.parametrize("bad, msg", [("0.1,x", "comma-separated"), ("1.5", r"in \[0, 1\]"), (",", "at least one")])
def test_sweep_bad_thresholds_say_what_to_give(tiny, tmp_path, capsys, bad, msg):
    ds, _, mapdir = tiny
    assert cli.main(["sweep", str(mapdir), str(ds), "--thresholds", bad, "--out", str(tmp_path / "s")]) == 2
    assert re.search(msg, capsys.readouterr().err)


def test_localize_exmaps_live_model_from_the_cli(tiny, tmp_path, capsys):
    ds, _, mapdir = tiny
    out, log = tmp_path / "exmaps.jsonl", tmp_path / "live.jsonl"
    argv = ["localize", str(mapdir), str(ds), "--out", str(out), "--no-prune", "--sampler", "prosac",
            "--quality", "exmaps", "--update", "--evidence", str(log)]
    assert cli.main(argv) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    recs = [json.loads(x) for x in log.read_text().splitlines()]
    assert {r["method"] for r in rows} == {"exmaps+update"} and recs[0]["format"] == "presist.exmaps-live"
    assert [r["image"] for r in recs[1:]] == [r["image"] for r in rows]  # one record per query, in order
    assert all(r["ransac_info"]["quality"] == "exmaps" for r in rows)
    assert all(len(rec["point3D_ids"]) <= r["n_inliers"] for rec, r in zip(recs[1:], rows))
    # Pruning with the filters does not combine with ExMaps' update (it updates the scores, not the filters).
    bad = ["localize", str(mapdir), str(ds), "--out", str(tmp_path / "b.jsonl"), "--sampler", "prosac",
           "--quality", "exmaps", "--update", "--evidence", str(tmp_path / "b.log")]
    assert cli.main(bad) == 2 and "--no-prune" in capsys.readouterr().err
