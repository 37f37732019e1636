"""Per-context check of priors against a synthetic store's ground truth (measuring only).

For every context (tracks.jsonl) with at least ``--min-masks`` masks: the true q25 (median over
the masks) and, per priors file, the median predicted q25 and its ratio to the truth; PASS when
the ratio is within ``--factor`` (3); and the median |ln(predicted q25 / true q25)| over the
context's masks and over all masks. Then the labels that live in several contexts (a cereal box
on a shelf, in a cart or a hand; a parked cart vs a cart in use): median predicted q25 per
(label, context), to see whether a source separates them.

The truth: with ``--truth-priors ORACLE.jsonl`` (``presist priors oracle``), each mask's true
remaining life at its image's time, what the priors predict and ``presist eval`` scores;
without, each track's ``true_q25`` in tracks.jsonl, its context's lifetime counted from
placement (which overstates the life left of objects whose lifetimes age).

    python scripts/eval_vis_contexts.py DATASET --priors vis=P1 table=P2 [--truth-priors ORACLE.jsonl]
        [--min-masks 20] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402


def _fmt(s: float) -> str:
    for unit, n in (("d", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if s >= n:
            return f"{s / n:.3g} {unit}"
    return f"{s:.3g} s"


def evaluate(dataset: str, priors: dict[str, str], min_masks: int = 20, factor: float = 3.0,
             truth_priors: str | None = None) -> dict:
    from presist.mapping.dataset import load
    from presist.persistence.priors_file import read_priors

    ds = load(dataset)
    preds = {name: {r.key: r.q25 for r in read_priors(p)} for name, p in priors.items()}
    keys = set.intersection(*(set(v) for v in preds.values()))
    remaining = None if truth_priors is None else {r.key: r.q25 for r in read_priors(truth_priors)}
    if remaining is not None:
        keys &= set(remaining)
    rows = defaultdict(lambda: defaultdict(list))  # context -> source -> q25s
    by_label = defaultdict(lambda: defaultdict(list))  # (label, context) -> source -> q25s
    for name, mid in sorted(keys):
        inst = ds.instances(name)[mid]
        tr = ds.tracks.get(inst.track) if inst.track else None
        if tr is None or (remaining is None and tr.true_q25 is None):
            continue
        ctx = tr.context or "?"
        true_q25 = tr.true_q25 if remaining is None else remaining[(name, mid)]
        rows[ctx]["truth"].append(true_q25)
        by_label[(inst.label, ctx)]["truth"].append(true_q25)
        for src, table in preds.items():
            rows[ctx][src].append(table[(name, mid)])
            by_label[(inst.label, ctx)][src].append(table[(name, mid)])
    contexts = []
    errs = defaultdict(list)
    for ctx, d in sorted(rows.items(), key=lambda kv: -len(kv[1]["truth"])):
        n = len(d["truth"])
        truth = float(np.median(d["truth"]))
        row = {"context": ctx, "masks": n, "true_q25": truth, "checked": n >= min_masks}
        for src in priors:
            med = float(np.median(d[src]))
            ratio = med / truth
            err = np.abs(np.log(np.asarray(d[src]) / np.asarray(d["truth"])))
            errs[src].append(err)
            row[src] = {"median_q25": med, "ratio": ratio, "within": bool(1 / factor <= ratio <= factor),
                        "median_abs_log_err": float(np.median(err))}
        contexts.append(row)
    overall = {src: {"median_abs_log_err": float(np.median(np.concatenate(errs[src]))) if errs[src] else None,
                     "within": sum(r[src]["within"] for r in contexts if r["checked"]),
                     "checked": sum(1 for r in contexts if r["checked"])} for src in priors}
    labels_multi = defaultdict(list)
    for (label, ctx) in by_label:
        labels_multi[label].append(ctx)
    shared = []
    for label, ctxs in sorted(labels_multi.items()):
        if len(ctxs) < 2:
            continue
        for ctx in sorted(ctxs):
            d = by_label[(label, ctx)]
            shared.append({"label": label, "context": ctx, "masks": len(d["truth"]),
                           "true_q25": float(np.median(d["truth"])),
                           **{src: float(np.median(d[src])) for src in priors}})
    return {"dataset": str(Path(dataset).resolve()), "priors": priors, "min_masks": min_masks, "factor": factor,
            "truth": ("remaining life at the image's time (presist priors oracle)" if remaining is not None
                      else "tracks.jsonl true_q25 (lifetime from placement)"),
            "truth_priors": None if truth_priors is None else str(Path(truth_priors).resolve()),
            "masks": len(keys), "contexts": contexts, "overall": overall, "shared_labels": shared}


def markdown(res: dict, shared: bool = True) -> str:
    srcs = list(res["priors"])
    remaining = str(res.get("truth", "")).startswith("remaining")
    truth_head = "true remaining q25" if remaining else "true q25"
    out = [f"| context | masks | {truth_head} | " + " | ".join(f"{s} median q25 (ratio)" for s in srcs) + " |",
           "|---|---|---|" + "---|" * len(srcs)]
    for r in res["contexts"]:
        cells = []
        for s in srcs:
            mark = ("✓" if r[s]["within"] else "✗") if r["checked"] else "–"
            cells.append(f"{_fmt(r[s]['median_q25'])} ({r[s]['ratio']:.2g}×) {mark}")
        out.append(f"| {r['context']} | {r['masks']} | {_fmt(r['true_q25'])} | " + " | ".join(cells) + " |")
    if res.get("overall"):
        ov = res["overall"]
        out.append("| **all** (median \\|ln q25 error\\|; contexts within 3×) | "
                   f"{res['masks']} | | " + " | ".join(
                       f"{ov[s]['median_abs_log_err']:.2f}; {ov[s]['within']}/{ov[s]['checked']}" for s in srcs) + " |")
    if not shared:
        return "\n".join(out)
    out.append("")
    out.append("| label | context | masks | true q25 | " + " | ".join(f"{s} median q25" for s in srcs) + " |")
    out.append("|---|---|---|---|" + "---|" * len(srcs))
    for r in res["shared_labels"]:
        out.append(f"| {r['label']} | {r['context']} | {r['masks']} | {_fmt(r['true_q25'])} | "
                   + " | ".join(_fmt(r[s]) for s in srcs) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--priors", nargs="+", required=True, metavar="NAME=PATH")
    ap.add_argument("--min-masks", type=int, default=20)
    ap.add_argument("--factor", type=float, default=3.0)
    ap.add_argument("--truth-priors", metavar="ORACLE_JSONL",
                    help="the truth per mask: this file's q25 (presist priors oracle: the remaining life at each "
                         "image's time) instead of tracks.jsonl's true_q25 (the lifetime from placement)")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    priors = dict(p.split("=", 1) for p in args.priors)
    res = evaluate(args.dataset, priors, args.min_masks, args.factor, args.truth_priors)
    print(markdown(res))
    for s in priors:
        checked = [r for r in res["contexts"] if r["checked"]]
        ok = sum(r[s]["within"] for r in checked)
        print(f"{s}: {ok}/{len(checked)} contexts with >= {args.min_masks} masks within {args.factor:g}x of the true median q25")
    if args.json:
        provenance.write_json(args.json, {"run": provenance.finish(run_meta), **res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
