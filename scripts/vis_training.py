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
    def f(v: Any) -> str:
        return "—" if v is None else f"{v:.3f}"

    lines = ["| model | labels | validation | kept by | epoch 0: loss / median / balanced | kept epoch | "
             "kept: loss / median / balanced |", "|---|---|---|---|---|---|---|"]
    for name, m in doc["models"].items():
        t = m["training"]
        e0, k = t.get("epoch_0", {}), t.get("kept", {})
        split = {"given": "a store never trained on", "frames": "random frames of the training stores"}.get(
            t.get("val_split"), str(t.get("val_split")))
        lines.append(f"| {name} | {', '.join(m['labels'])}{' (fine-tune)' if m['fine_tuned'] else ''} | {split} | "
                     f"{t.get('select')} | {' / '.join(f(e0.get(x)) for x in KEYS)} | {k.get('epoch')} of "
                     f"{t.get('epochs_run')} | {' / '.join(f(k.get(x)) for x in KEYS)} |")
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
