"""scripts/bench_query.py runs end to end on a small synthetic map and writes its outputs."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest


def _bench():
    path = Path(__file__).resolve().parents[2] / "scripts" / "bench_query.py"
    spec = importlib.util.spec_from_file_location("bench_query", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_query_on_a_small_synthetic_map(tmp_path):
    pytest.importorskip("torch")
    bench = _bench()
    out = tmp_path / "bq"
    assert bench.main(["--sizes", "3000", "--per-image", "300", "--synthetic-queries", "2",
                       "--backends", "numpy", "--k", "3", "--out", str(out)]) == 0
    doc = json.loads((out / "bench_query.json").read_text())
    (s,) = doc["synthetic"]
    assert set(s["rows"]) == {"brute / numpy", "hnsw ef=12", "retrieval / numpy"}
    for r in s["rows"].values():
        # Planted matches are found; the moved short-lived ones are pruned before matching.
        assert r["correct_match_pct"] > 95 and r["inlier_pct"] > 95
    assert (out / "cost_vs_map_size.png").stat().st_size > 0
    assert "retrieval / numpy" in (out / "bench_query.md").read_text()


def _demo_layout(tmp_path_factory, name: str) -> Path:
    """The tiny map laid out as a `presist demo` folder (dataset/, map_oracle/)."""
    import shutil

    from tests.tiny_map import tiny_map

    ds_dir, _, map_dir = tiny_map(tmp_path_factory)
    demo = tmp_path_factory.mktemp(name)
    (demo / "dataset").symlink_to(ds_dir)
    shutil.copytree(map_dir, demo / "map_oracle")
    return demo


def test_bench_query_on_a_demo_layout_reports_tails_cold_start_and_pruning(tmp_path_factory):
    """The demo part on the tiny map laid out as a `presist demo` folder: the cold start (fresh load,
    saved graph opened), per-row first query and tails, and pruning against none per search."""
    demo = _demo_layout(tmp_path_factory, "bq_demo")
    bench = _bench()
    out = demo / "out"
    assert bench.main(["--demo-dir", str(demo), "--queries", "3", "--only", "hnsw ef=12", "--hnsw-ef", "12",
                       "--k", "2", "--sizes", "--out", str(out)]) == 0
    d = json.loads((out / "bench_query.json").read_text())["demo"]
    cold = d["cold"]
    assert cold["index"]["source"] == "file" and cold["index"]["mmap"] and cold["search"] == "hnsw"
    assert cold["first_ms"] > 0 and cold["rest"]["median"] > 0 and cold["lazy_build_s"] > 0
    # each prune order x search, plus the float32-storage graph beside the default fp16 one
    assert set(d["rows"]) == {f"{p} / full / {s}" for p in ("none", "after", "before")
                              for s in ("exact numpy", "hnsw ef=12")} | {"after / full / hnsw ef=12 flat"}
    # storage changes the graph's vector precision, not which points are searched
    flat, fp16 = d["rows"]["after / full / hnsw ef=12 flat"], d["rows"]["after / full / hnsw ef=12"]
    assert flat["searched"] == fp16["searched"]
    for label, r in d["rows"].items():
        assert r["search"] == ("hnsw" if "hnsw" in label else "exact numpy")
        assert r["first_ms"] > 0 and r["median_ms"] <= r["p90_ms"] <= r["p99_ms"] <= r["max_ms"]
    md = (out / "bench_query.md").read_text()
    assert "Cold start" in md and "Pruning against no pruning" in md and "| hnsw ef=12 | before |" in md


def test_bench_query_goals_runs_only_the_goal_rows_each_over_all_queries(tmp_path_factory):
    """--goals: the cold start, the default row and `none` with the same search, beside the exact
    full-map rows, not interleaved; the goal lines judge both the cold start and the default row."""
    demo = _demo_layout(tmp_path_factory, "bq_goals")
    bench = _bench()
    out = demo / "out"
    assert bench.main(["--demo-dir", str(demo), "--queries", "3", "--goals", "--sizes", "--out", str(out)]) == 0
    doc = json.loads((out / "bench_query.json").read_text())
    d = doc["demo"]
    assert doc["goals_only"] and d["interleave"] is False and doc["synthetic"] == []
    assert set(d["rows"]) == {f"{p} / full / exact numpy" for p in ("none", "after", "before")} | {
        bench.DEFAULT_ROW, "none / full / hnsw ef=12"}
    assert "faiss" in doc["machine"] and "OpenMP threads" in doc["machine"]
    # the graph walk's distance computations are counted for the HNSW rows only
    assert d["rows"][bench.DEFAULT_ROW]["ndis_per_feature"] > 2
    assert d["rows"]["after / full / exact numpy"]["ndis_per_feature"] is None
    goals = bench.goal_lines(doc)
    assert any("as `presist localize` runs it" in g for g in goals)
    assert any(f"`{bench.DEFAULT_ROW}` (each row over all queries in turn)" in g for g in goals)
    assert all(("**met**" in g) != ("**missed**" in g) for g in goals if g.startswith("* "))
