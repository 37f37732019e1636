"""PreSIST-Vis models on a held-out store: presist eval scores and the demo's inlier gain, base / adapted / truth.

On a store no model was trained on (a ``presist demo --out DEMO --seed S`` run: its dataset, SfM,
query features and the ``none`` / ``existence`` rows are reused), for every checkpoint given:

1. ``presist priors vis`` of every mask (``--role all``), a map with those priors (the demo's
   reconstruction, only the priors differ) and the demo's localization with pruning at 0.25;
   the inlier ratio's share of the achievable gain ``(model - none) / (existence - none)``;
2. ``--base NAME=CKPT``: also deployed with the evidence loop (``localize --update --evidence``)
   and then ``presist vis adapt``-ed on that map's own evidence (seed ``--adapt-seeds``, one per
   base, in order), once per bounds rule of ``--adapt-rules`` (default: ``llr``, vis adapt's
   default), giving ``NAME+adapt`` (the first rule) and ``NAME+adapt:RULE``, evaluated the same way;
3. ``presist eval`` of all their priors files (with ``table``, ``oracle-context`` and ``oracle``
   on the same masks) and the per-context check against the true remaining life
   (``scripts/eval_vis_contexts.py --truth-priors``).

Every step's outputs stay in ``--work`` and a rerun skips what is there. ``--out FILE.json`` (the
run file docs/vis.md renders): per model its role, card, Brier / MAE / B-Acc, mean inlier ratio,
iterations and gain shares; per context the median q25s and errors.

    python scripts/eval_vis_adapt.py DEMO --work W --base base0=A.pt base1=B.pt --truth truth0=C.pt truth1=D.pt
        [--adapt-seeds 0 1] [--adapt-rules llr count] [--out docs/results/vis/adapt.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402


def _pairs(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"expected NAME=CHECKPOINT, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = v
    return out


def _rows(path: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


ROLE_TEXT = {"base": "base", "adapted": "base + `vis adapt`", "truth": "generator truth", "other": "reference"}


def _spread(vals: list[float]) -> str:
    """mean ± half the range (two seeds: their half difference)."""
    import numpy as np

    v = [x for x in vals if x is not None]
    if not v:
        return "—"
    return f"{np.mean(v):.4g} ± {(max(v) - min(v)) / 2:.2g}" if len(v) > 1 else f"{v[0]:.4g}"


def _over(ms: list[dict[str, Any]], models: dict[str, dict[str, Any]] | None = None) -> str:
    """What differs between a role's rows: the adapt seeds, the training seeds, or nothing (one
    model's rows repeated: their ± 0 is no seed spread). Adapted rows also name their bases'
    training seeds when those differ (``models``: the run's models, to look the bases up)."""
    adapted = ms[0]["role"] == "adapted"
    seeds = [m.get("adapt_seed") if adapted else m.get("train_seed") for m in ms]
    kind = "adapt seeds" if adapted else "training seeds"
    if len(ms) == 1:
        return f"one {kind[:-1]} ({seeds[0]})"
    if adapted and models is not None:
        base_seeds = [(models.get(m.get("base") or "") or {}).get("train_seed") for m in ms]
        if len(set(base_seeds)) > 1:
            return (f"bases of training seeds {', '.join(map(str, base_seeds))}, "
                    f"adapt seeds {', '.join(map(str, seeds))}")
    if len(set(seeds)) == 1:
        return f"the same {kind[:-1]} ({seeds[0]}) {len(ms)}×: no seed spread"
    return f"{kind} {', '.join(map(str, seeds))}"


def _role(m: dict[str, Any]) -> str:
    """The role's text; an adapted model's with its bounds rule (runs before rules name none: count)."""
    text = ROLE_TEXT.get(m["role"], m["role"])
    if m["role"] == "adapted":
        text += f" (rule `{m.get('bounds_rule') or 'count'}`)"
    return text


def markdown(doc: dict[str, Any]) -> str:
    """The models' table, then mean ± half-range per role (and rule) over their seeds, then the references."""
    def pct(v: float | None) -> str:
        return "—" if v is None else f"{100 * v:.1f}"

    lines = ["| model | role | labels | seed | Brier ↓ | MAE ↓ | B-Acc ↑ | inliers % | share of the achievable gain |",
             "|---|---|---|---|---|---|---|---|---|"]
    by_role: dict[str, list[dict[str, Any]]] = {}
    for name, m in doc["models"].items():
        e = m["eval"]
        seed = m.get("adapt_seed") if m["role"] == "adapted" else m.get("train_seed")
        lines.append(f"| `{name}` | {_role(m)} | {', '.join(m['labels'])} | {seed} | "
                     f"{e['brier']:.4f} | {e['mae']:.3f} ± {e['mae_sd']:.3f} | {e['bacc']:.3f} ± {e['bacc_sd']:.3f} | "
                     f"{pct(m['inlier_ratio'])} | {pct(m['share_inliers'])} % |")
        by_role.setdefault(_role(m), []).append(m)
    lines += ["", "Mean ± half the range over the seeds:", "",
              "| role | models | over | Brier ↓ | MAE ↓ | B-Acc ↑ | inliers % | share of the achievable gain % |",
              "|---|---|---|---|---|---|---|---|"]
    for role, ms in by_role.items():
        lines.append(f"| {role} | {len(ms)} | {_over(ms, doc['models'])} | {_spread([m['eval']['brier'] for m in ms])} | "
                     f"{_spread([m['eval']['mae'] for m in ms])} | {_spread([m['eval']['bacc'] for m in ms])} | "
                     f"{_spread([100 * m['inlier_ratio'] for m in ms if m['inlier_ratio'] is not None])} | "
                     f"{_spread([100 * m['share_inliers'] for m in ms if m['share_inliers'] is not None])} |")
    refs = doc["references"]
    lines += ["", "References on the same store: " + "; ".join(
        f"`{n}` Brier {r['eval']['brier']:.4f}, MAE {r['eval']['mae']:.3f}, B-Acc {r['eval']['bacc']:.3f}"
        + (f", inliers {pct(r.get('inlier_ratio'))} % ({pct(r.get('share_inliers'))} % of the gain)"
           if r.get("inlier_ratio") is not None else "")
        for n, r in refs.items() if "eval" in r)
        + f"; no pruning {pct(refs['none']['inlier_ratio'])} %, `existence` (prunes exactly what has left) "
          f"{pct(refs['existence']['inlier_ratio'])} %."]
    return "\n".join(lines)


def contexts_markdown(doc: dict[str, Any]) -> str:
    """Median q25 per context against the true remaining life (eval_vis_contexts' table)."""
    import eval_vis_contexts

    res = {"priors": {n: "" for n in doc["contexts_sources"]}, "contexts": doc["contexts"],
           "overall": doc["contexts_overall"], "truth": doc["contexts_truth"], "masks": doc["contexts_masks"]}
    return eval_vis_contexts.markdown(res, shared=False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", help="a presist demo folder of the held-out store (dataset/, sfm_work/, query_features/, results/)")
    ap.add_argument("--work", required=True, help="priors, maps, results, evidence, adapted models go here")
    ap.add_argument("--base", nargs="*", default=[], metavar="NAME=CKPT", help="models to adapt (and evaluate)")
    ap.add_argument("--truth", nargs="*", default=[], metavar="NAME=CKPT", help="generator-truth models to evaluate")
    ap.add_argument("--other", nargs="*", default=[], metavar="NAME=CKPT", help="more models to evaluate (references)")
    ap.add_argument("--adapt-seeds", type=int, nargs="*", help="adapt seed per --base (default 0, 1, ...)")
    ap.add_argument("--adapt", nargs="*", default=[], metavar="KEY=VALUE", help="presist vis adapt options (AdaptConfig)")
    ap.add_argument("--adapt-rules", nargs="*", metavar="RULE",
                    help="vis adapt's bounds rules (llr, its default; llr:MIN_LLR; count): every base is adapted "
                         "once per rule, NAME+adapt with the first, NAME+adapt:RULE with the others (default: llr)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    import torch

    torch.set_num_threads(args.threads)
    from presist.mapping.build import build_map
    from presist.mapping.dataset import load
    from presist.mapping.priors_vis import predict_dataset
    from presist.persistence.vis.card import card_of
    from presist.persistence.vis.checkpoint import load_checkpoint
    from presist.reloc import cli
    from presist.reloc.evidence import EvidenceUpdater
    from presist.reloc.gain import gain_table
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.pruning import PruneConfig
    from presist.reloc.ransac import RansacConfig
    from presist.reloc.results import localize_to_file
    from presist.reloc.vis_adapt import run_adapt

    demo, work = Path(args.demo), Path(args.work)
    state = json.loads((demo / "demo.json").read_text())
    seed, poses = int(state["seed"]), state.get("poses", "auto")
    ds_dir = demo / "dataset"
    ds = load(ds_dir)
    cache = demo / "query_features"
    for d in ("priors", "maps", "results", "evidence", "models", "eval"):
        (work / d).mkdir(parents=True, exist_ok=True)
    bases, truths, others = _pairs(args.base), _pairs(args.truth), _pairs(args.other)
    adapt_seeds = args.adapt_seeds if args.adapt_seeds else list(range(len(bases)))
    from presist.reloc.vis_adapt import parse_rule, rule_text

    rules = args.adapt_rules if args.adapt_rules else ["llr"]
    if len(adapt_seeds) != len(bases):
        raise SystemExit(f"--adapt-seeds takes one seed per --base ({len(bases)})")
    try:
        bounds_kws = [parse_rule(r) for r in rules]
    except ValueError as e:
        raise SystemExit(f"--adapt-rules: {e}") from None
    acfg: dict[str, Any] = {}
    for kv in args.adapt:
        k, v = kv.split("=", 1)
        acfg[k] = json.loads(v)

    def deploy(name: str, ckpt: str, evidence: bool = False) -> dict[str, Path]:
        priors, mapdir = work / "priors" / f"{name}.jsonl", work / "maps" / name
        res = work / "results" / f"{name}.jsonl"
        if not priors.exists() or not any(True for _ in open(priors)):
            predict_dataset(ds_dir, priors, ckpt, role="all", device="cpu", progress=False)
        if not (mapdir / "map.json").exists():
            build_map(ds_dir, mapdir, priors, {"sfm": {"seed": seed, "poses": poses}}, work=demo / "sfm_work",
                      log=lambda s: None)
        conf = LocalizeConfig(name=name, seed=seed, prune=PruneConfig(threshold=0.25), ransac=RansacConfig(seed=seed),
                              departed=True)
        localize_to_file(mapdir, ds_dir, res, conf, feature_cache=cache, progress=False)
        out = {"priors": priors, "map": mapdir, "results": res}
        if evidence:
            log = work / "evidence" / f"{name}.jsonl"
            conf_e = LocalizeConfig(name=f"{name}+evidence", seed=seed, prune=PruneConfig(threshold=0.25),
                                    ransac=RansacConfig(seed=seed), departed=True)
            res_e = work / "results" / f"{name}+evidence.jsonl"
            localize_to_file(mapdir, ds_dir, res_e, conf_e, feature_cache=cache, progress=False,
                             evidence=lambda pmap: EvidenceUpdater(pmap, log))
            out.update(evidence=log, results_evidence=res_e)
        print(f"eval_vis_adapt: {name} deployed ({out['results']})", flush=True)
        return out

    models: dict[str, dict[str, Any]] = {}
    for (name, ckpt), aseed in zip(bases.items(), adapt_seeds):
        d = deploy(name, ckpt, evidence=True)
        models[name] = {"role": "base", "checkpoint": str(Path(ckpt).resolve()), **d}
        for i, bounds_kw in enumerate(bounds_kws):
            # The first rule's model is NAME+adapt, the others' NAME+adapt:RULE (same base, map, log and seed).
            aname = f"{name}+adapt" + ("" if i == 0 else f":{rule_text(bounds_kw)}")
            adapted = work / "models" / f"{aname}.pt"
            info = run_adapt(ckpt, d["map"], ds_dir, [d["evidence"]], adapted, {**acfg, "seed": aseed}, progress=False,
                             **bounds_kw)
            da = deploy(aname, str(adapted))
            models[aname] = {"role": "adapted", "checkpoint": str(adapted), "base": name, "adapt_seed": aseed,
                             "bounds_rule": rule_text(bounds_kw),
                             "adapt": {k: info[k] for k in ("epochs_run", "best_epoch", "val_loss", "val_loss_base",
                                                            "masks_interval", "masks_right", "masks")}, **da}
    for role, group in (("truth", truths), ("other", others)):
        for name, ckpt in group.items():
            models[name] = {"role": role, "checkpoint": str(Path(ckpt).resolve()), **deploy(name, ckpt)}

    # presist eval on the same masks, with the reference sources of the same store.
    refs = {}
    for src in ("table", "oracle-context", "oracle"):
        p = work / "priors" / f"ref_{src}.jsonl"
        if not p.exists():
            assert cli.main(["priors", src, str(ds_dir), "--role", "all", "--out", str(p)]) == 0
        refs[src] = p
    names = [*models, *refs]
    files = [str(m["priors"]) for m in models.values()] + [str(p) for p in refs.values()]
    ev_dir = work / "eval"
    if not (ev_dir / "eval.json").exists() or json.loads((ev_dir / "eval.json").read_text()).get("priors", {}).keys() != set(names):
        assert cli.main(["eval", str(ds_dir), "--priors", *files, "--names", *names, "--out", str(ev_dir)]) == 0
    ev = json.loads((ev_dir / "eval.json").read_text())
    import eval_vis_contexts

    ctx = eval_vis_contexts.evaluate(str(ds_dir), {n: f for n, f in zip(names, files) if n != "oracle"},
                                     truth_priors=str(refs["oracle"]))

    rows = _rows(demo / "results" / "none.jsonl") + _rows(demo / "results" / "existence.jsonl")
    for m in models.values():
        rows += _rows(m["results"])
        if m.get("results_evidence"):
            rows += _rows(m["results_evidence"])
    table_rows = [r for r in _rows(demo / "results" / "table.jsonl")]
    oracle_rows = [r for r in _rows(demo / "results" / "oracle.jsonl")]
    gain = gain_table(rows + table_rows + oracle_rows)["all"]
    out_models = {}
    for name, m in models.items():
        doc = load_checkpoint(m["checkpoint"])
        s = ev["sources"][name]
        g = gain.get(name, {})
        ge = gain.get(f"{name}+evidence", {})
        out_models[name] = {
            "role": m["role"], "base": m.get("base"), "adapt_seed": m.get("adapt_seed"), "adapt": m.get("adapt"),
            "bounds_rule": m.get("bounds_rule"),
            "card": card_of(doc).get("summary"), "labels": sorted(card_of(doc).get("labels", {})),
            "train_seed": (doc.get("train_config") or {}).get("seed"),
            "eval": {k: s.get(k) for k in ("mae", "mae_sd", "bacc", "bacc_sd", "brier")},
            "inlier_ratio": g.get("inlier_ratio"), "share_inliers": g.get("share_inliers"),
            "iterations": g.get("iterations"), "share_iterations": g.get("share_iterations"),
            "evidence": None if not ge else {"inlier_ratio": ge.get("inlier_ratio"), "share_inliers": ge.get("share_inliers")},
        }
    refs_out = {n: {"eval": {k: ev["sources"][n].get(k) for k in ("mae", "mae_sd", "bacc", "bacc_sd", "brier")},
                    **({"inlier_ratio": gain[n]["inlier_ratio"], "share_inliers": gain[n]["share_inliers"]}
                       if n in gain else {})} for n in refs}
    for n in ("none", "existence"):
        refs_out[n] = {"inlier_ratio": gain[n]["inlier_ratio"], "iterations": gain[n]["iterations"]}
    doc = {"store": {"name": ds.name, "preset": ds.meta.get("preset"), "seed": ds.meta.get("seed"), "demo": str(demo.resolve())},
           "models": out_models, "references": refs_out, "eval_config": ev.get("config"), "eval_queries": ev.get("queries"),
           "contexts": ctx["contexts"], "contexts_overall": ctx["overall"], "contexts_truth": ctx["truth"],
           "contexts_masks": ctx["masks"], "contexts_sources": [n for n in names if n != "oracle"],
           "adapt_config": acfg}
    for name, m in out_models.items():
        e = m["eval"]
        print(f"{name:24s} {m['role']:8s} Brier {e['brier']:.4f}  MAE {e['mae']:.3f}  B-Acc {e['bacc']:.3f}  "
              f"inliers {100 * (m['inlier_ratio'] or 0):.2f} % (share {m['share_inliers'] if m['share_inliers'] is None else round(100 * m['share_inliers'])} %)")
    if args.out:
        provenance.write_json(args.out, {"run": provenance.finish(run_meta), **doc})
    return 0


if __name__ == "__main__":
    sys.exit(main())
