"""Does the detection model transfer, and does self-calibration stand in for ground truth?

    python scripts/evidence_calibration.py STORE MAPDIR --work DIR --out FILE.json [--folds]

On one synthetic store (``STORE``, with its map ``MAPDIR``, typically built with an uninformative
constant prior, ``presist priors constant --q25 "30 days" --q75 "1 year"``) this runs, resuming
from ``--work``:

1. ``gt``: ``presist calibrate`` on the store's own ground truth (the best the graded detector can
   be calibrated here; the shipped model was calibrated on the default preset, seed 1);
2. ``shipped``: ``presist localize --update`` with the built-in model, then ``presist calibrate
   --self`` over that log gives ``self`` (EM, no ground truth);
3. ``localize --update`` with the ``self`` and the ``gt`` model;
4. the relocalization rows without evidence (``none``: pruning at 0.25 with the prior alone) and
   the ground-truth bound ``existence`` (prunes exactly the departed points);
5. ``eval-map`` of every evidence log (MAE, balanced accuracy, Brier, ECE) and the relocalization
   summary of every row (inlier ratio, RANSAC iterations, share of kept correspondences on
   departed objects, median translation error);
6. how far the models are apart: per (outcome, bin) the log likelihood ratio log L1/L0 of the
   shipped and the self-calibrated model against the store's ground-truth one, weighted by how
   often the outcome occurs (present points, ground truth counts).

``--folds`` also runs the shipped model with ``--evidence-fold independent`` (every look counted,
the loop before the session fold) to show the effect of one effective observation per session.
Writes FILE.json (command, date, machine beside the numbers) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import Dataset

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from presist.persistence.atomic import atomic_write_text  # noqa: E402


def reloc_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["success"]]
    ratio = [r["inlier_ratio"] for r in rows if r["inlier_ratio"] is not None]
    its = [r["iterations"] for r in rows if r["iterations"] is not None]
    terr = [r["t_err"] for r in ok if r["t_err"] is not None]
    kept = [r["departed"]["kept"] for r in rows if (r.get("departed") or {}).get("kept") is not None]
    return {"queries": len(rows), "localized": len(ok), "inlier_ratio": float(np.mean(ratio)) if ratio else None,
            "iterations": float(np.mean(its)) if its else None, "t_err_median": float(np.median(terr)) if terr else None,
            "departed_kept": float(np.mean(kept)) if kept else None}


def departed_by_last_look(pmap: PersistentMap, ds: Dataset, log: Path) -> int:
    """Ground truth: how many of the points a log looked at had gone by their last look."""
    from presist.reloc.evidence import point_truth, read_log

    truth = point_truth(pmap, ds)
    last: dict[int, float] = {}
    for r in read_log(log).records:
        for pid in list(r["detected"]) + list(r["missed"]):
            last[int(pid)] = float(r["time"])
    if not last:
        return 0
    rows = pmap.rows_of(np.fromiter(last, dtype=np.int64))
    t = np.fromiter(last.values(), dtype=np.float64)
    return int((truth.removed[rows] <= t).sum())


def model_distance(model: Any, ref: Any) -> dict[str, Any]:
    """Weighted mean |log LR - log LR_ref| over outcomes and bins, weights = the reference's
    ground-truth counts of present points (how often each outcome occurs), and the share of
    observations whose recorded kind (detection / miss) differs."""
    def llr(m: Any) -> np.ndarray:
        return np.log(np.asarray(m.p_outcome["present"])) - np.log(np.asarray(m.p_outcome["departed"]))

    counts = ref.counts or {}
    oc = counts.get("outcomes", {})
    w = np.asarray(oc.get("present"), np.float64) + np.asarray(oc.get("departed"), np.float64)
    a, b = llr(model), llr(ref)
    return {"mean_abs_log_lr": float((w * np.abs(a - b)).sum() / w.sum()),
            "kind_differs": float((w * ((a >= 0) != (b >= 0))).sum() / w.sum())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("store", metavar="STORE", help="a synthetic store (ground truth for gt / eval-map only)")
    ap.add_argument("map", metavar="MAPDIR", help="its map (an uninformative prior is the case studied)")
    ap.add_argument("--work", required=True, metavar="DIR", help="logs, results and models (a rerun resumes)")
    ap.add_argument("--out", required=True, metavar="FILE.json")
    ap.add_argument("--name", help="the store's label in the output (default: its dataset name)")
    ap.add_argument("--folds", action="store_true", help="also the shipped model with fold 'independent'")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.sfm import quiet_colmap
    from presist.reloc.eval_map import evaluate_map
    from presist.reloc.evidence import DetectionModel, EvidenceUpdater, existence_map
    from presist.reloc.evidence.calibration import calibrate
    from presist.reloc.evidence.selfcal import self_calibrate
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.pruning import PruneConfig
    from presist.reloc.results import localize_to_file

    quiet_colmap(False)
    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    ds = load(args.store)
    cache = work / "features"
    timings: dict[str, float] = {}

    def step(name: str, path: Path, fn: Any) -> None:
        if path.exists():
            return
        t0 = time.perf_counter()
        fn()
        timings[name] = time.perf_counter() - t0
        print(f"[{name}] {timings[name]:.0f} s", flush=True)

    models: dict[str, DetectionModel] = {"shipped": DetectionModel()}
    gt_path = work / "model_gt.json"
    step("calibrate_gt", gt_path, lambda: atomic_write_text(
        gt_path, json.dumps(calibrate(PersistentMap.load(args.map), ds, feature_cache=cache).to_dict(), indent=1)))
    models["gt"] = DetectionModel.load(gt_path)

    def evidence_run(name: str, model: DetectionModel, fold: str = "session") -> None:
        res, log = work / f"res_{name}.jsonl", work / f"ev_{name}.jsonl"
        conf = LocalizeConfig(name=f"{name}+evidence", prune=PruneConfig(threshold=0.25), departed=True)
        step(f"localize_{name}", res, lambda: localize_to_file(
            args.map, ds, res, conf, feature_cache=cache,
            evidence=lambda pmap: EvidenceUpdater(pmap, log, model, fold=fold)))

    evidence_run("shipped", models["shipped"])
    self_path = work / "model_self.json"
    step("calibrate_self", self_path, lambda: atomic_write_text(
        self_path, json.dumps(self_calibrate(PersistentMap.load(args.map), work / "ev_shipped.jsonl").to_dict(), indent=1)))
    models["self"] = DetectionModel.load(self_path)
    evidence_run("self", models["self"])
    evidence_run("gt", models["gt"])
    runs = ["shipped", "self", "gt"]
    if args.folds:
        evidence_run("shipped_independent", models["shipped"], fold="independent")
        runs.append("shipped_independent")
    for name, thr, mk in (("none", 0.25, lambda: args.map), ("existence", 0.5, lambda: existence_map(PersistentMap.load(args.map), ds))):
        res = work / f"res_{name}.jsonl"
        conf = LocalizeConfig(name=name, prune=PruneConfig(threshold=thr), departed=True)
        step(f"localize_{name}", res, lambda res=res, conf=conf, mk=mk: localize_to_file(mk(), ds, res, conf, feature_cache=cache))

    pmap = PersistentMap.load(args.map)
    doc: dict[str, Any] = {"store": {"path": str(Path(args.store).resolve()), "name": args.name or ds.name,
                                     "preset": ds.meta.get("preset"), "seed": ds.meta.get("seed")},
                           "map": str(Path(args.map).resolve()), "eval_map": {}, "reloc": {}, "models": {}}
    for name in runs:
        em = work / f"eval_{name}.json"
        step(f"eval_map_{name}", em, lambda em=em, name=name: atomic_write_text(
            em, json.dumps(evaluate_map(pmap, ds, work / f"ev_{name}.jsonl"))))
        e = json.loads(em.read_text())
        keep = ("mae", "bacc", "brier", "ece", "n", "n_departed", "reliability")
        doc["eval_map"][name] = {k: e["evidence"][k] for k in keep}
        doc["eval_map"].setdefault("prior", {k: e["prior"][k] for k in keep})
        doc["eval_map"][name]["per_day"] = [{"day": d["day"], "brier": d["evidence"]["brier"], "mae": d["evidence"]["mae"],
                                             "bacc": d["evidence"]["bacc"]} for d in e["per_day"]]
    doc["eval_map"] = {"prior": doc["eval_map"].pop("prior"), **doc["eval_map"]}  # the prior's row first
    doc["eval_map"]["prior"]["per_day"] = [{"day": d["day"], "brier": d["prior"]["brier"], "mae": d["prior"]["mae"],
                                            "bacc": d["prior"]["bacc"]} for d in json.loads((work / "eval_shipped.json").read_text())["per_day"]]
    for name in ["none", *runs, "existence"]:
        rows = [json.loads(x) for x in (work / f"res_{name}.jsonl").read_text().splitlines() if x.strip()]
        doc["reloc"][name] = reloc_summary(rows)
    for name, m in models.items():
        doc["models"][name] = {"source": m.source, "vs_gt": model_distance(m, models["gt"]) if name != "gt" else None}
        if name == "self":
            doc["models"][name]["em"] = (m.counts or {}).get("em")
    # EM's settings, offline on the shipped run's log (no relocalization): how far each lands from gt
    variants = work / "self_variants.json"
    if not variants.exists():
        rows = []
        for k, fit in ((0.0, False), (1000.0, False), (0.0, True), (1000.0, True)):
            m = self_calibrate(pmap, work / "ev_shipped.jsonl", prior_strength=k, fit_hazard=fit)
            em = (m.counts or {}).get("em") or {}
            rows.append({"prior_strength": k, "fit_hazard": fit, "vs_gt": model_distance(m, models["gt"]),
                         "points_departed": em.get("points_departed"), "hazard_scale": em.get("hazard_scale"),
                         "iterations": em.get("iterations")})
        atomic_write_text(variants, json.dumps(rows, indent=1))
    doc["self_variants"] = json.loads(variants.read_text())
    doc["points_departed_truth"] = departed_by_last_look(pmap, ds, work / "ev_shipped.jsonl")
    doc["timings_s"] = timings
    doc["seconds"] = time.perf_counter() - t_start
    doc["run"] = provenance.finish(run)
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    plot_reliability(doc, Path(args.out).with_suffix(".png"))
    print(markdown(doc))
    return 0


def plot_reliability(doc: dict[str, Any], path: Path) -> None:
    """Reliability diagram of the beliefs with each model (and the prior alone), one PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from presist.persistence.atomic import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    colors = {"prior": "0.35", "shipped": "tab:blue", "self": "tab:orange", "gt": "tab:green",
              "shipped_independent": "tab:red"}
    for name, e in doc["eval_map"].items():
        rel = [r for r in e["reliability"] if r["n"]]
        ax.plot([r["mean_s"] for r in rel], [r["present"] for r in rel], marker="o", ms=3, color=colors.get(name),
                label=f"{name} (Brier {e['brier']:.3f}, ECE {e['ece']:.3f})")
    ax.set_xlabel("predicted S(t_query), per decile")
    ax.set_ylabel("share still present (ground truth)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"{doc['store']['name']}: beliefs with evidence, uninformative prior", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def markdown(doc: dict[str, Any]) -> str:
    """One store's comparison: beliefs (eval-map) and relocalization per detection model."""
    f = lambda v, s=".3f": "—" if v is None else format(v, s)  # noqa: E731
    ev, rl = doc["eval_map"], doc["reloc"]
    label = {"prior": "prior only (no evidence)", "shipped": "shipped model", "self": "self-calibrated (EM)",
             "gt": "store's ground-truth calibration", "shipped_independent": "shipped, every look independent",
             "none": "no evidence", "existence": "existence (ground truth)"}
    lines = ["| beliefs | Brier ↓ | ECE ↓ | MAE ↓ | bacc ↑ | model vs gt: mean abs log LR |", "|---|---|---|---|---|---|"]
    for name, e in ev.items():
        vs = (doc["models"].get(name.replace("_independent", "")) or {}).get("vs_gt") if name != "prior" else None
        lines.append(f"| {label.get(name, name)} | {f(e['brier'], '.4f')} | {f(e['ece'], '.4f')} | {f(e['mae'])} | "
                     f"{f(e['bacc'])} | {f(vs['mean_abs_log_lr']) if vs else '—'} |")
    if doc.get("self_variants"):
        lines += ["", f"| EM settings (offline, over the shipped run's log) | mean abs log LR vs gt | "
                      f"recorded kind differs from gt | points gone by their last look (truth: "
                      f"{doc.get('points_departed_truth', '—')}) | prior hazard scale |", "|---|---|---|---|---|"]
        for v in doc["self_variants"]:
            what = ("map prior as is" if not v["fit_hazard"] else "prior hazard fitted") + (
                f", Dirichlet {v['prior_strength']:g}" if v["prior_strength"] else "")
            lines.append(f"| {what} | {f(v['vs_gt']['mean_abs_log_lr'])} | {f(v['vs_gt']['kind_differs'])} | "
                         f"{f(v['points_departed'], '.0f')} | {f(v['hazard_scale'], '.2f')} |")
    lines += ["", "| relocalization | inlier ratio | iterations | kept on departed | median t err |", "|---|---|---|---|---|"]
    for name, r in rl.items():
        rn = "none" if name == "none" else name
        lines.append(f"| {label.get(rn, rn)} | {f(r['inlier_ratio'])} | {f(r['iterations'], '.0f')} | "
                     f"{f(r['departed_kept'])} | {f(r['t_err_median'])} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
