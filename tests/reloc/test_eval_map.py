"""eval-map catches evidence that makes the map's beliefs worse.

The case built for it: the tiny store mapped with an uninformative prior (every point predicted
present for a month or more), so the only way for the beliefs to learn that objects left between
day 1 and day 3 is the evidence loop. Real evidence must lower the Brier score and the
calibration error of the beliefs; the same log with its evidence inverted (every detection a
miss and vice versa, likelihoods swapped) must raise them -- so the checks below fail when
evidence misleads."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.tiny_map import tiny_map


@pytest.fixture(scope="module")
def const_case(tmp_path_factory):
    from presist.mapping.build import build_map
    from presist.reloc.cli import main

    ds, _, mapdir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("eval_map_case")
    work = root / "map.work"
    shutil.copytree(str(mapdir) + ".work", work)  # the shared map's SfM, reused (not written to)
    pri = root / "const.jsonl"
    assert main(["priors", "constant", str(ds), "--q25", "30 days", "--q75", "1 year", "--out", str(pri)]) == 0
    build_map(ds, root / "map", pri, {"sfm": {"seed": 0}}, work=work, log=lambda s: None)
    log = root / "ev.jsonl"
    assert main(["localize", str(root / "map"), str(ds), "--out", str(root / "res.jsonl"), "--update",
                 "--evidence", str(log)]) == 0
    return ds, root, log


def _inverted(log, out):
    """The log with every observation's evidence pointing the other way: L1 <-> L0."""
    lines = log.read_text().splitlines()
    recs = [json.loads(x) for x in lines[1:]]
    for r in recs:
        r["detected"], r["missed"] = r["missed"], r["detected"]
        # a detection (P_M, P_F) = (1 - L1, L0) becomes a miss (L1', 1 - L0') with L1' = L0, L0' = L1
        pm_d, pm_m = r["p_miss_detected"], r["p_miss_missed"]
        pf_d, pf_m = r["p_false_detected"], r["p_false_missed"]
        r["p_miss_detected"], r["p_false_detected"] = pf_m, pm_m
        r["p_miss_missed"], r["p_false_missed"] = pf_d, pm_d
        for k in ("outcome", "bin"):
            if f"{k}_detected" in r:
                r[f"{k}_detected"], r[f"{k}_missed"] = r[f"{k}_missed"], r[f"{k}_detected"]
        r.pop("row", None)
    out.write_text("\n".join([lines[0], *map(json.dumps, recs)]) + "\n")
    return out


def _improves(doc) -> bool:
    """What eval-map must show for evidence we can trust: a better Brier score and calibration."""
    p, e = doc["prior"], doc["evidence"]
    return e["brier"] < p["brier"] and e["ece"] <= p["ece"]


def test_eval_map_passes_real_evidence_and_fails_inverted_evidence(const_case, tmp_path):
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.reloc.eval_map import evaluate_map

    ds_dir, root, log = const_case
    ds = load(ds_dir)
    pmap = PersistentMap.load(root / "map")
    good = evaluate_map(pmap, ds, log)
    assert good["records_used"] > 0 and good["prior"]["n_departed"] > 0
    assert _improves(good), (good["prior"]["brier"], good["evidence"]["brier"])
    # the day with the departures gains the most
    day = max(good["per_day"], key=lambda d: d["prior"]["n_departed"])
    assert day["evidence"]["brier"] < day["prior"]["brier"]
    bad = evaluate_map(pmap, ds, _inverted(log, tmp_path / "inverted.jsonl"))
    assert not _improves(bad)
    assert bad["evidence"]["brier"] > bad["prior"]["brier"] > good["evidence"]["brier"]


def test_eval_map_writes_the_reliability_diagram_and_its_numbers(const_case, tmp_path):
    from presist.reloc.cli import main

    ds, root, log = const_case
    assert main(["eval-map", str(root / "map"), str(ds), "--evidence", str(log), "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "eval_map.json").read_text())
    for g in ("prior", "evidence"):
        rel = doc[g]["reliability"]
        assert len(rel) == 10 and sum(r["n"] for r in rel) == doc[g]["n"]
        for r in rel:  # each bin holds the pairs whose S falls in it
            assert r["n"] == 0 or r["lo"] <= r["mean_s"] <= r["hi"]
        # the share present per bin, weighted back, is the overall share present
        present = sum(r["n"] * r["present"] for r in rel if r["n"]) / doc[g]["n"]
        assert present == pytest.approx(1 - doc[g]["n_departed"] / doc[g]["n"])
        assert doc[g]["ece"] == pytest.approx(sum(r["n"] * abs(r["mean_s"] - r["present"]) for r in rel if r["n"])
                                              / doc[g]["n"])
    png = (tmp_path / "eval_map_reliability.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert "Reliability" in (tmp_path / "eval_map.md").read_text()
    assert np.isfinite(doc["evidence"]["brier"])
