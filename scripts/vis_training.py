"""The training records of PreSIST-Vis checkpoints: model card, validation split, stopping rule, history.

For each checkpoint (``NAME=CKPT``): what ``presist vis card`` prints (the card's summary, the
validation split, the stopping rule), epoch 0 (the zero-initialised head: the training mean, or
for a fine-tune the starting model) and the kept epoch with both validation numbers the history
records (the balanced loss the rule minimizes, the median |ln q25 error| of the validation masks
plain and balanced), and the whole history, to plot or compare.

    python scripts/vis_training.py NAME=CKPT [NAME=CKPT ...] [--out docs/results/vis/training.json]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

KEYS = ("val_loss", "val_median_abs_log_q25", "val_median_abs_log_q25_balanced")


def summarize(checkpoints: dict[str, str]) -> dict[str, Any]:
    from presist.mapping.priors_vis import model_summary
    from presist.persistence.vis.checkpoint import load_checkpoint

    out = {}
    for name, path in checkpoints.items():
        s = model_summary(path)
        hist = (load_checkpoint(path).get("train") or {}).get("history") or []
        out[name] = {"checkpoint": Path(path).name, "id": s["id"], "card": s["card"].get("summary"),
                     "labels": sorted(s["card"].get("labels", {})), "training": s["training"],
                     "fine_tuned": bool(s["card"].get("fine_tuned_from")),
                     "seed": (s.get("train_config") or {}).get("seed"),
                     "epochs": (s.get("train_config") or {}).get("epochs"),
                     "history": [{k: r.get(k) for k in ("epoch", "train_loss", *KEYS)} for r in hist]}
    return {"models": out}


def markdown(doc: dict[str, Any]) -> str:
    """One row per checkpoint; then, for the trainings that differ only in their seed (same labels,
    split, stopping rule, epochs), each number's mean ± half the range over those seeds."""
    import numpy as np

    def f(v: Any) -> str:
        return "—" if v is None else f"{v:.3f}"

    def spread(vals: list[Any], fmt: str = ".3f") -> str:
        v = [x for x in vals if x is not None]
        if len(v) < 2:  # one seed has it (the 0.1.0 checkpoint predates the balanced median): no spread
            return "—" if not v else f"{v[0]:{fmt}} (one seed)"
        return f"{np.mean(v):{fmt}} ± {(max(v) - min(v)) / 2:{fmt}}"

    def split_text(t: dict[str, Any]) -> str:
        return {"given": "a store never trained on", "frames": "random frames of the training stores"}.get(
            t.get("val_split"), str(t.get("val_split")))

    def labels(m: dict[str, Any]) -> str:
        return f"{', '.join(m['labels'])}{' (fine-tune)' if m['fine_tuned'] else ''}"

    lines = ["| model | labels | seed | validation | kept by | epoch 0: loss / median / balanced | kept epoch | "
             "kept: loss / median / balanced |", "|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple, list[tuple[str, dict[str, Any]]]] = {}
    for name, m in doc["models"].items():
        t = m["training"]
        e0, k = t.get("epoch_0", {}), t.get("kept", {})
        lines.append(f"| {name} | {labels(m)} | {m.get('seed')} | {split_text(t)} | "
                     f"{t.get('select')} | {' / '.join(f(e0.get(x)) for x in KEYS)} | {k.get('epoch')} of "
                     f"{t.get('epochs_run')} | {' / '.join(f(k.get(x)) for x in KEYS)} |")
        key = (labels(m), t.get("val_split"), t.get("select"), m.get("epochs"), (t.get("init") or {}).get("sha1"))
        groups.setdefault(key, []).append((name, m))
    seeded = [g for g in groups.values() if len({m.get("seed") for _, m in g}) > 1]
    if seeded:
        lines += ["", "Mean ± half the range over the training seeds:", "",
                  "| models | labels | seeds | epoch 0: loss / median / balanced | kept epoch | kept: loss / median / balanced |",
                  "|---|---|---|---|---|---|"]
        for g in seeded:
            ts = [m["training"] for _, m in g]
            e0 = " / ".join(spread([t.get("epoch_0", {}).get(x) for t in ts]) for x in KEYS)
            kept = " / ".join(spread([t.get("kept", {}).get(x) for t in ts]) for x in KEYS)
            lines.append(f"| {', '.join(n for n, _ in g)} | {labels(g[0][1])} | "
                         f"{', '.join(str(m.get('seed')) for _, m in g)} | {e0} | "
                         f"{spread([t.get('kept', {}).get('epoch') for t in ts], '.1f')} | {kept} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", metavar="NAME=CKPT")
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    doc = summarize(dict(c.split("=", 1) for c in args.checkpoints))
    print(markdown(doc))
    if args.out:
        provenance.write_json(args.out, {"run": provenance.finish(run_meta), **doc})
    return 0


if __name__ == "__main__":
    sys.exit(main())
