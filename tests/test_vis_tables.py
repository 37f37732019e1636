"""The vis result tables say what each ± is over (scripts/eval_vis_adapt.py, scripts/vis_training.py)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    sys.path.insert(0, str(ROOT / "scripts"))  # the scripts import their siblings (provenance)
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _model(role: str, brier: float, train_seed: int = 0, adapt_seed: int | None = None, share: float = 0.5) -> dict:
    return {"role": role, "labels": ["oracle"], "train_seed": train_seed, "adapt_seed": adapt_seed,
            "bounds_rule": "llr:5" if role == "adapted" else None,
            "eval": {"brier": brier, "mae": 0.1, "mae_sd": 0.01, "bacc": 0.8, "bacc_sd": 0.01},
            "inlier_ratio": 0.75, "share_inliers": share}


def test_adapt_table_names_what_the_spread_is_over():
    mod = _script("eval_vis_adapt")
    doc = {"models": {"b": _model("base", 0.07), "b1": _model("base", 0.07),
                      "b+adapt": _model("adapted", 0.06, adapt_seed=0), "b1+adapt": _model("adapted", 0.064, adapt_seed=1),
                      "t0": _model("truth", 0.08, 0, share=0.8), "t1": _model("truth", 0.09, 1, share=0.9)},
           "references": {"none": {"inlier_ratio": 0.7}, "existence": {"inlier_ratio": 0.8}}}
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]]
            for r in mod.markdown(doc).split("Mean ± half the range")[1].splitlines() if r.startswith("| ") and "---" not in r}
    assert rows["base"][1] == "the same training seed (0) 2×: no seed spread"
    assert rows["base + `vis adapt` (rule `llr:5`)"][1:3] == ["adapt seeds 0, 1", "0.062 ± 0.002"]
    assert rows["generator truth"][1:3] == ["training seeds 0, 1", "0.085 ± 0.005"]
    assert rows["generator truth"][-1] == "85 ± 5"
    # Bases of two training seeds: the adapted rows name both seeds.
    doc["models"]["b1"]["train_seed"] = 1
    for n, b in (("b+adapt", "b"), ("b1+adapt", "b1")):
        doc["models"][n]["base"] = b
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]]
            for r in mod.markdown(doc).split("Mean ± half the range")[1].splitlines() if r.startswith("| ") and "---" not in r}
    assert rows["base"][1] == "training seeds 0, 1"
    assert rows["base + `vis adapt` (rule `llr:5`)"][1] == "bases of training seeds 0, 1, adapt seeds 0, 1"


def test_training_table_spreads_over_training_seeds_only():
    mod = _script("vis_training")

    def m(seed: int, loss: float, epoch: int, labels=("oracle",), fine_tuned=True) -> dict:
        kept = {"epoch": epoch, "val_loss": loss, "val_median_abs_log_q25": 0.5, "val_median_abs_log_q25_balanced": None}
        return {"labels": list(labels), "fine_tuned": fine_tuned, "seed": seed, "epochs": 30,
                "training": {"epoch_0": {"val_loss": 1.5}, "kept": kept, "epochs_run": 30, "val_split": "given",
                             "select": "loss", "init": {"sha1": "ab"}}}

    doc = {"models": {"base": m(0, 0.4, 200, ("oracle-context",), False), "s0": m(0, 1.0, 10), "s1": m(1, 1.2, 14)}}
    md = mod.markdown(doc)
    assert "| s1 | oracle (fine-tune) | 1 |" in md
    spread = md.split("Mean ± half the range over the training seeds:")[1].strip().splitlines()[2:]
    assert spread == ["| s0, s1 | oracle (fine-tune) | 0, 1 | 1.500 ± 0.000 / — / — | 12.0 ± 2.0 | "
                      "1.100 ± 0.100 / 0.500 ± 0.000 / — |"]
    # A number only one seed's checkpoint has (the 0.1.0 file predates the balanced median) has no spread.
    doc["models"]["s1"]["training"]["kept"]["val_median_abs_log_q25_balanced"] = 0.7
    spread = mod.markdown(doc).split("Mean ± half the range over the training seeds:")[1]
    assert "/ 0.700 (one seed) |" in spread and "0.700 ± 0.000" not in spread
    del doc["models"]["s1"]  # one seed per training: no spread row
    assert "Mean ± half the range" not in mod.markdown(doc)
