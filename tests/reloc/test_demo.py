"""`presist demo` on the tiny synthetic preset: every stage, the report, and resuming."""
from __future__ import annotations

import json

import pytest

from presist.reloc.demo import DemoError, run_demo


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)
    out = tmp_path_factory.mktemp("demo")
    logs: list[str] = []
    rep = run_demo(out, preset="tiny", seed=0, log=logs.append)
    return out, rep, logs


def test_demo_writes_report_for_three_methods(demo):
    from presist.mapping.dataset import load

    out, rep, logs = demo
    n_queries = len(load(out / "dataset").by_role("query"))
    on_disk = json.loads((out / "report" / "report.json").read_text())
    anchor = {"exmaps", "vis-prosac", "vis+prosac", "vis+exmaps"}
    assert set(on_disk["methods"]) == {"none", "table", "oracle", "vis", "table+evidence", "oracle+evidence",
                                       "existence"} | anchor
    for name, m in on_disk["methods"].items():
        assert m["n_queries"] == n_queries, name
    assert len(on_disk["per_query"]) == 11 * n_queries
    # The anchor rows: PROSAC ordered (ExMaps with its live model: one log record per query), the
    # hard-query statistics beside the mean, in the report and in gain.md.
    assert all(r["ransac_info"]["sampler"] == "prosac" for r in on_disk["per_query"] if r["method"] in anchor)
    assert len((out / "evidence" / "exmaps.jsonl").read_text().splitlines()) == 1 + n_queries
    assert on_disk["methods"]["vis+prosac"]["n_kept"] == on_disk["methods"]["vis"]["n_kept"]  # same pruning
    assert on_disk["methods"]["exmaps"]["n_kept"] == on_disk["methods"]["none"]["n_kept"]  # nothing pruned
    assert all(m["iterations_paired"] == n_queries for m in on_disk["methods"].values())
    assert "## Hard queries" in (out / "report" / "report.md").read_text()
    # Evidence rows: one log record per query, eval-map and the gain table beside the report.
    for src in ("table", "oracle"):
        assert len((out / "evidence" / f"{src}.jsonl").read_text().splitlines()) == 1 + n_queries
        assert json.loads((out / f"eval_map_{src}" / "eval_map.json").read_text())["evidence"]["n"] > 0
    gain = json.loads((out / "report" / "gain.json").read_text())
    assert gain["all"]["existence"]["share_inliers"] in (1.0, None)
    # Ground truth of the synthetic store on every line: the share of correspondences on objects
    # gone by the query time; the existence row keeps none of them, and the true prior fewer than
    # no pruning (in sum: pruning before matching re-runs the ratio test among the survivors).
    assert all("departed" in r for r in on_disk["per_query"])
    assert all(r["departed"]["n_kept"] == 0 for r in on_disk["per_query"] if r["method"] == "existence")
    dep = {m: sum(r["departed"]["n_kept"] for r in on_disk["per_query"] if r["method"] == m)
           for m in ("none", "oracle")}
    assert dep["none"] > 0 and dep["oracle"] <= dep["none"]
    assert gain["all"]["none"]["departed_kept"] > 0 == gain["all"]["existence"]["departed_kept"]
    assert "gone by the query time" in (out / "report" / "gain.md").read_text()
    assert "geometric mean" in (out / "report" / "gain.md").read_text()
    for f in ("report.md", "inlier_ratio_vs_days.png", "iterations_vs_days.png"):
        assert (out / "report" / f).stat().st_size > 0
    assert any("Inl. %" in line for line in logs)
    # The SfM ran once: the oracle map reused the table map's reconstruction.
    meta_t = json.loads((out / "map_table" / "map.json").read_text())
    meta_o = json.loads((out / "map_oracle" / "map.json").read_text())
    assert meta_t["work"] == meta_o["work"]
    assert meta_t["counts"]["points"] == meta_o["counts"]["points"]
    # Pruning never adds correspondences; the unfiltered baseline keeps all of them.
    per = {(r["method"], r["image"]): r for r in on_disk["per_query"]}
    for (method, image), r in per.items():
        if method == "none":
            assert r["n_kept"] == r["n_matches"]
        else:
            assert r["n_kept"] <= r["n_matches"]


def test_demo_rerun_reuses_every_stage(demo):
    out, rep, _ = demo
    before = {m: (out / "results" / f"{m}.jsonl").read_text() for m in ("none", "table", "oracle", "vis")}
    logs: list[str] = []
    rep2 = run_demo(out, preset="tiny", seed=0, log=logs.append)
    reused = [line for line in logs if "reused" in line]
    assert len(reused) == 21  # synth, 3 priors, 3 maps, query features, 11 localizations, 2 eval-maps
    after = {m: (out / "results" / f"{m}.jsonl").read_text() for m in before}
    assert after == before
    assert rep2["methods"] == rep["methods"]


def test_demo_refuses_a_different_preset_in_the_same_dir(demo):
    out, *_ = demo
    with pytest.raises(DemoError, match="preset"):
        run_demo(out, preset="default", seed=0)
    # The map poses are part of the demo too (the tiny demo ran with the default, auto).
    assert json.loads((out / "demo.json").read_text())["poses"] == "auto"
    with pytest.raises(DemoError, match="poses 'auto'.*poses 'known'"):
        run_demo(out, preset="tiny", seed=0, poses="known")


def test_analyze_pruning_labels_every_correspondence(demo, capsys):
    """scripts/analyze_pruning.py on the finished tiny demo: shares add up, transient points are pruned."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "scripts" / "analyze_pruning.py"
    spec = importlib.util.spec_from_file_location("analyze_pruning", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, *_ = demo
    capsys.readouterr()
    assert mod.main([str(out)]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "%" in line]
    assert lines
    rows = {c[0]: c[1:] for c in ([x.strip() for x in line.strip("|").split("|")] for line in lines)}
    assert sum(float(v[0].rstrip(" %")) for v in rows.values()) == pytest.approx(100.0, abs=0.5)
    # Columns: share, true inliers, on departed objects, share of outliers, pruned (table),
    # pruned (oracle), outliers pruned (oracle).
    pct = {c: [float(x.rstrip(" %")) for x in v] for c, v in rows.items()}
    # The true prior never prunes structure or fixtures, which never leave (both are in the
    # tiny store's views).
    assert {"structure", "fixture"} <= pct.keys()
    for ctx in ("structure", "fixture"):
        assert pct[ctx][2] == 0.0 and pct[ctx][5] == 0.0, ctx
    # Objects that have all left by the query times (shoppers, carts) are mostly pruned by it.
    departed = [c for c, v in pct.items() if v[2] == 100.0]
    assert departed
    for ctx in departed:
        assert pct[ctx][5] >= 50.0, (ctx, pct[ctx])
    # The labels follow the map's rule: each point's label is the vote its oracle prior came
    # from — that track's true q25 (or the background's), exactly, or at a two-way tie the lower
    # of the two middle votes (the map then holds their geometric mean, which is larger).
    import numpy as np

    from presist.mapping import PersistentMap
    from presist.mapping.association import BACKGROUND_Q25
    from presist.mapping.dataset import load

    ds = load(out / "dataset")
    pmap = PersistentMap.load(out / "map_oracle")
    labels = mod.point_tracks(pmap, ds)
    # The oracle's q25 is each sighting's remaining life, so a track's votes differ per image and
    # an even number of them gives a geometric mean of two: the point's q25 lies within its owner
    # track's votes (or is the background's), bar ties between two owners, where the label is the
    # lower middle vote's and the map holds its geometric mean with a larger one: never below.
    from presist.persistence.priors_file import read_priors

    votes: dict[str | None, list[float]] = {None: [BACKGROUND_Q25]}
    for rec in read_priors(out / "priors_oracle.jsonl"):
        votes.setdefault(ds.instances(rec.image)[rec.mask_id].track, []).append(rec.q25)
    lo = np.array([min(votes.get(t, [np.inf])) for t in labels])
    hi = np.array([max(votes.get(t, [-np.inf])) for t in labels])
    inside = (pmap.q25 >= lo * (1 - 1e-9)) & (pmap.q25 <= hi * (1 + 1e-9))
    assert (pmap.q25 >= lo * (1 - 1e-9)).all() and inside.mean() > 0.8, inside.mean()
    assert None in labels and len(set(labels)) > 2  # structure and several objects



def test_demo_links_a_report_html_that_loads_in_chromium(demo):
    """The demo's last lines point at report.html; every image in it decodes in headless Chromium."""
    from tests.reloc.test_html_report import _chromium, _loaded_images

    out, _, logs = demo
    page = out / "report" / "report.html"
    assert any(str(page) in line for line in logs[-3:])
    doc = page.read_text()
    # 2 plots + 2 maps x 2 map images x (points, dense) heat-maps + 4 methods x (2 worst + 2 best) drawings
    assert doc.count("<img ") == 2 + 2 * 2 * 2 + 4 * 4
    imgs, _ = _loaded_images(_chromium(), page)
    assert len(imgs) == 26 and all(i["w"] > 0 for i in imgs), [i["alt"] for i in imgs if i["w"] == 0]
