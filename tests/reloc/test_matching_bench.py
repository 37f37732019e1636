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
