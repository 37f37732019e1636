"""Query latency as a robot sees it: the map's saved HNSW graph is opened (not built) before the first
query, each run's first query and the map load are reported apart, and the report gives median /
p90 / p99 / max per method."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from presist.mapping import PersistentMap
from presist.mapping import descriptor_index as di
from presist.mapping.dataset import load
from presist.reloc.localize import LocalizeConfig, Localizer
from presist.reloc.matching import MapMatcher, MatchConfig, cuda_available, resolve_search
from presist.reloc.report import write_report
from presist.reloc.results import localize_to_file
from presist.reloc.summary import latency_stats, time_stats

pytest.importorskip("faiss")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from tests.tiny_map import tiny_map

    ds_dir, _, map_dir = tiny_map(tmp_path_factory)  # shared, read-only: a copy is written to
    root = tmp_path_factory.mktemp("latency")
    shutil.copytree(map_dir, root / "map")
    return root, load(ds_dir), map_dir


def test_presist_map_saves_the_graph_and_localize_opens_it_before_the_first_query(tiny, capsys):
    root, ds, shared = tiny
    # `presist map` (build_map -> PersistentMap.save) wrote the graph beside the descriptors.
    assert (shared / di.INDEX_FILE).is_file() and json.loads((shared / "map.json").read_text())["descriptor_index"]
    pmap = PersistentMap.load(root / "map")
    loc = Localizer(pmap, LocalizeConfig())
    info = loc.prepare()
    assert info["index"]["source"] == "file" and info["index"]["mmap"] and info["search"] == "hnsw"
    assert info["read_s"] > 0 and info["total_s"] >= info["read_s"] + info["prepare_s"] - 1e-9
    # The whole-map search is the map's own graph: nothing is left to build inside a query.
    assert loc.map_matcher._full._hnsw.index is pmap.descriptor_index().index
    out = root / "r.jsonl"
    rows = localize_to_file(root / "map", ds.root, out, {"prune": {"threshold": 0.25}}, progress=False)
    assert "descriptor index" not in capsys.readouterr().err  # current graph: no rebuild message
    assert [r["run_query"] for r in rows] == list(range(len(rows)))
    first = rows[0]["map_load"]
    assert first["index"]["source"] == "file" and first["total_s"] > 0
    assert all(r["map_load"] is None for r in rows[1:])
    # The saved graph gives the matches a graph built in memory gives (the same graph).
    mm = MapMatcher(pmap.unit_descriptors(), MatchConfig())  # no map: builds its own
    for im in ds.by_role("query")[:3]:
        kp, desc = loc.features(ds, im.name)
        from presist.mapping.features import descriptors_to_float

        q = descriptors_to_float(desc)
        a, b = loc.map_matcher.full.match(q), mm.full.match(q)
        assert a.query_idx.tolist() == b.query_idx.tolist() and a.map_idx.tolist() == b.map_idx.tolist()


def test_a_map_without_its_graph_rebuilds_it_once_with_a_message(tiny, capsys):
    root, ds, _ = tiny
    m = root / "map_noindex"
    shutil.copytree(root / "map", m)
    (m / di.INDEX_FILE).unlink()
    rows = localize_to_file(m, ds.root, root / "r2.jsonl", {"prune": {"threshold": 0.25}}, progress=False)
    err = capsys.readouterr().err
    assert "descriptor index no descriptor_index.faiss" in err and "saved to" in err
    assert rows[0]["map_load"]["index"]["source"] == "rebuilt"
    assert (m / di.INDEX_FILE).is_file()
    rows2 = localize_to_file(m, ds.root, root / "r3.jsonl", {"prune": {"threshold": 0.25}}, progress=False)
    assert "descriptor index" not in capsys.readouterr().err
    assert rows2[0]["map_load"]["index"]["source"] == "file"
    assert [r["n_inliers"] for r in rows2] == [r["n_inliers"] for r in rows]


def test_latency_statistics_put_the_first_query_apart():
    t = [5.0, 0.02, 0.03, 0.04, 0.05, 0.30]
    rows = [{"image": f"q{i}", "method": "m", "time": float(i), "success": True, "time_s": v,
             "time_match_s": v / 2, "run_query": i, "map_load": {"total_s": 1.5, "read_s": 1.0,
                                                                  "index": {"source": "file"}} if i == 0 else None}
            for i, v in enumerate(t)]
    lat = latency_stats(rows)
    rest = np.array(t[1:])
    assert lat["first_query_s"] == 5.0 and lat["runs"] == 1 and lat["map_load_s"] == 1.5
    q = lat["query_s"]
    assert q["median"] == pytest.approx(np.median(rest)) and q["max"] == pytest.approx(0.30)
    assert q["p90"] == pytest.approx(np.percentile(rest, 90)) and q["p99"] == pytest.approx(np.percentile(rest, 99))
    assert q["n"] == 5 and lat["index"]["source"] == "file"
    # Two runs (a resumed file): each run's first query is a first query.
    rows[3] = {**rows[3], "run_query": 0, "map_load": {"total_s": 2.5}}
    lat2 = latency_stats(rows)
    assert lat2["runs"] == 2 and lat2["first_query_s"] == pytest.approx(np.median([5.0, 0.04]))
    assert lat2["map_load_s"] == pytest.approx(2.0)
    # Lines written before run_query existed: the earliest query is the first.
    old = [{k: v for k, v in r.items() if k not in ("run_query", "map_load")} for r in rows]
    lat3 = latency_stats(old)
    assert lat3["first_query_s"] == 5.0 and lat3["query_s"]["n"] == 5 and lat3["map_load_s"] is None
    assert time_stats([]) is None and time_stats([None]) is None


def test_report_json_md_and_html_show_the_latency(tiny, tmp_path):
    root, ds, _ = tiny
    if not (root / "r.jsonl").exists():  # run alone (-k): the first test's results file
        localize_to_file(root / "map", ds.root, root / "r.jsonl", {"prune": {"threshold": 0.25}}, progress=False)
    rep = write_report([root / "r.jsonl"], tmp_path / "rep")
    lat = rep["methods"]["prune@0.25"]["latency"]
    assert lat["runs"] == 1 and lat["map_load_s"] > 0 and lat["first_query_s"] > 0
    assert {"median", "p90", "p99", "max"} <= set(lat["query_s"])
    saved = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert saved["methods"]["prune@0.25"]["latency"]["query_s"]["n"] == len(ds.by_role("query")) - 1
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "## Query latency" in md and "| p99 |" in md and "hnsw" in md
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "id='latency'" in html and "First query" in html


def test_the_default_search_is_the_cpu_graph_without_a_gpu():
    """backend auto: exact torch on CUDA when torch sees a GPU, else numpy with the method asked for."""
    conf = MatchConfig()
    assert conf.backend == "auto" and conf.method == "hnsw"
    if cuda_available():
        assert resolve_search(conf) == ("brute", "torch", "cuda")
    else:
        assert resolve_search(conf) == ("hnsw", "numpy", "cpu")
    assert resolve_search(MatchConfig(device="cpu")) == ("hnsw", "numpy", "cpu")
    assert resolve_search(MatchConfig(method="brute", backend="torch", device="cpu")) == ("brute", "torch", "cpu")
    if not cuda_available():
        assert resolve_search(MatchConfig(method="flann")) == ("flann", "numpy", "cpu")
        from presist.reloc.matching import MatchConfigError

        with pytest.raises(MatchConfigError, match="no CUDA device"):
            resolve_search(MatchConfig(device="cuda"))


def test_localize_prints_the_latency_of_its_run(tiny, capsys):
    from presist.reloc import cli

    root, ds, _ = tiny
    assert cli.main(["localize", str(root / "map"), str(ds.root), "--out", str(root / "cli.jsonl")]) == 0
    out = capsys.readouterr().out
    assert "query median" in out and "/ p99" in out and "first query" in out and "map load" in out
