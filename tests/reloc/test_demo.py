"""`presist demo` on the tiny synthetic preset: every stage, the report, and resuming."""
from __future__ import annotations

import json

import pytest

from reloc.demo import DemoError, run_demo


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    pytest.importorskip("mapping.synth", reason="mapping/synth/ (synthetic store) not available")
    pytest.importorskip("mapping.build", reason="mapping/build.py (map stage) not available")
    from mapping.sfm import quiet_colmap

    quiet_colmap(False)
    out = tmp_path_factory.mktemp("demo")
    logs: list[str] = []
    rep = run_demo(out, preset="tiny", seed=0, log=logs.append)
    return out, rep, logs


def test_demo_writes_report_for_three_methods(demo):
    from mapping.dataset import load

    out, rep, logs = demo
    n_queries = len(load(out / "dataset").by_role("query"))
    on_disk = json.loads((out / "report" / "report.json").read_text())
    assert set(on_disk["methods"]) == {"none", "table", "oracle", "vis"}
    for name, m in on_disk["methods"].items():
        assert m["n_queries"] == n_queries, name
    assert len(on_disk["per_query"]) == 4 * n_queries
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
    assert len(reused) == 12  # synth, 3 priors, 3 maps, query features, 4 localizations
    after = {m: (out / "results" / f"{m}.jsonl").read_text() for m in before}
    assert after == before
    assert rep2["methods"] == rep["methods"]


def test_demo_refuses_a_different_preset_in_the_same_dir(demo):
    out, *_ = demo
    with pytest.raises(DemoError, match="preset"):
        run_demo(out, preset="default", seed=0)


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
    # The true prior never prunes structure or fixtures, which never leave.
    for ctx in ("structure", "fixture"):
        if ctx in rows:
            assert float(rows[ctx][5].rstrip(" %")) == 0.0
