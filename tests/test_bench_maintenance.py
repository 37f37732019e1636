"""scripts/bench_maintenance.py's goals: the default strategy's and the optional maintained+readjust's,
each against remapped on the same rows (hand-made rows, no store)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_maintenance", ROOT / "scripts" / "bench_maintenance.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


def _row(strategy: str, day: int, loc: float, cost: float) -> dict:
    return {"strategy": strategy, "day": day, "inlier_ratio": 0.7, "localized_share": loc, "map_cost_s": cost,
            "prior_cost_s": 0.0, "n_points": 100, "iterations_mean": 10.0, "map_rotation_error_all_deg": 1.0,
            "localized_share_refit": loc, "r_err_median_refit": 0.9}


def test_goals_of_the_optional_strategy_are_its_own() -> None:
    b = _bench()
    rows = []
    for d in range(9):
        rows += [_row("maintained", d, 0.25, 2.0), _row("remapped", d, 0.5, 10.0),
                 _row("maintained+readjust", d, 0.5, 3.0)]
    g = b.goals(rows)
    assert not g["localized_share_met"] and g["localized_share_days_below_95pct"] == [7, 8]
    assert abs(g["cost_ratio"] - 0.2) < 1e-12 and g["cost_met"]
    o = b.goals(rows, "maintained+readjust")
    assert o["localized_share_met"] and abs(o["localized_share_ratio_min"] - 1.0) < 1e-12
    assert abs(o["cost_ratio"] - 0.3) < 1e-12 and not o["cost_met"]
    md = b.readjust_markdown({"days": rows, "readjust_every": 1, "goals": g, "goals_optional": {"maintained+readjust": o}})
    assert "| maintained+readjust | 100.0% | 100.0% (none) | 30.0% |" in md
    assert "maintained+readjust" not in b.STRATEGIES and "maintained+readjust" in b.OPTIONAL
