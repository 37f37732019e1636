"""How often the censored lifetimes ``presist vis adapt`` derives from a map's evidence hold (measuring only).

``vis adapt`` reads no ground truth; this script does, to check its input: for every mask and
each rule of ``--rules`` (``count``, ``llr`` or ``llr:MIN_LLR``; default: both rules, the first
is the per-context table) the evidence bounds (``reloc.vis_adapt.evidence_bounds``, its defaults otherwise), the object's
true remaining life from tracks.jsonl (``removed`` minus the map image's time; never removed:
infinite), per context: how many bounds are interval- and right-censored and how many hold
(``lo < T <= hi``; right-censored: ``T > lo``); an interval bound fails *late* when the object had
left before the last query that "saw" it (a detection after it left: a false match, a
look-alike restocked in its slot, points that are not the object's), *early* when it was still
there at the first miss (an occlusion, a viewpoint the descriptors did not survive).

    python scripts/check_vis_bounds.py MAPDIR DATASET --evidence LOG [LOG ...] [--rules llr count llr:2 ...]
        [--out docs/results/vis/bounds.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

KEYS = ("interval", "interval_ok", "interval_late", "interval_early", "right", "right_ok")


def check(map_dir: str, dataset: str, logs: list[str], rules: list[str] | None = None) -> dict[str, Any]:
    """Per rule (the first is also the document's top level): per context the counts of KEYS."""
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap

    ds = load(dataset)
    pmap = PersistentMap.load(map_dir)
    from presist.reloc.vis_adapt import parse_rule

    rules = rules or ["llr", "count"]
    try:
        kws = {r: parse_rule(r) for r in rules}
    except ValueError as e:
        raise SystemExit(f"--rules: {e}") from None
    per = {r: _check_one(pmap, ds, dataset, logs, kw) for r, kw in kws.items()}
    return {**per[rules[0]], "rule": rules[0], "rules": per}


def _check_one(pmap: Any, ds: Any, dataset: str, logs: list[str], kw: dict[str, Any]) -> dict[str, Any]:
    from presist.reloc.vis_adapt import evidence_bounds

    b = evidence_bounds(pmap, ds, logs, log=lambda s: None, **kw)
    tracks = {}
    with open(Path(dataset) / "tracks.jsonl") as f:
        for line in f:
            if line.strip():
                t = json.loads(line)
                tracks[t["track"]] = t
    stat: dict[str, Counter] = defaultdict(Counter)
    inst_of: dict[str, dict[int, str]] = {}
    for (img, mid), (lo, hi) in b.bounds.items():
        if img not in inst_of:
            meta = json.loads((ds.root / "masks" / f"{img}.json").read_text())
            inst_of[img] = {int(i["id"]): i["track"] for i in meta["instances"]}
        t = tracks[inst_of[img][mid]]
        removed = t.get("removed")
        rem = np.inf if removed is None else float(removed) - ds.image(img).time
        c = stat[t["context"]]
        if np.isfinite(hi):
            c["interval"] += 1
            if lo < rem <= hi:
                c["interval_ok"] += 1
            else:
                c["interval_late" if rem <= lo else "interval_early"] += 1
        else:
            c["right"] += 1
            c["right_ok"] += int(rem > lo)
    order = sorted(stat, key=lambda k: -(stat[k]["interval"] + stat[k]["right"]))
    return {"contexts": {k: {key: int(stat[k][key]) for key in KEYS} for k in order}, "bounds_stats": b.stats,
            "masks": b.masks, "masks_bounded": len(b.bounds)}


def _pct(a: int, n: int) -> str:
    return "—" if not n else f"{100 * a / n:.0f} %"


SHORT = ("shopper", "hand", "cart", "parked", "promo")  # lives of minutes to hours: the contexts vis adapt lengthened


def rules_markdown(doc: dict[str, Any]) -> str:
    """One line per rule: how many bounds it gives and how often they hold, all and the short-lived contexts."""
    from presist.reloc.vis_adapt import MIN_LLR

    lines = ["| rule | interval-censored | hold | fail late | fail early | right-censored | hold | all bounds hold | "
             "short-lived contexts' bounds hold |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in doc["rules"].items():
        tot: Counter = Counter()
        short: Counter = Counter()
        for ctx, c in r["contexts"].items():
            tot.update(c)
            if ctx in SHORT:
                short.update(c)
        n, ok = tot["interval"] + tot["right"], tot["interval_ok"] + tot["right_ok"]
        ns, oks = short["interval"] + short["right"], short["interval_ok"] + short["right_ok"]
        st = r.get("bounds_stats", {})
        desc = ("`count`: one detected point sees it" if st.get("rule") == "count" else
                f"`llr`, min_llr {st.get('min_llr', 0):g}" + (" (the default)" if st.get("min_llr") == MIN_LLR else ""))
        lines.append(f"| {desc} | {tot['interval']} | {_pct(tot['interval_ok'], tot['interval'])} | "
                     f"{_pct(tot['interval_late'], tot['interval'])} | {_pct(tot['interval_early'], tot['interval'])} | "
                     f"{tot['right']} | {_pct(tot['right_ok'], tot['right'])} | {_pct(ok, n)} of {n} | "
                     f"{_pct(oks, ns)} of {ns} |")
    return "\n".join(lines)


def markdown(doc: dict[str, Any]) -> str:
    pct = _pct
    st = doc.get("bounds_stats", {})
    rule = st.get("rule", "count") + (f", min_llr {st['min_llr']:g}" if "min_llr" in st else "")
    lines = [f"Rule `{rule}`, per context:", "", "| context | interval-censored | hold | fail late (seen after it left) | fail early | right-censored | hold |",
             "|---|---|---|---|---|---|---|"]
    tot: Counter = Counter()
    for ctx, c in doc["contexts"].items():
        tot.update(c)
        lines.append(f"| {ctx} | {c['interval']} | {pct(c['interval_ok'], c['interval'])} | "
                     f"{pct(c['interval_late'], c['interval'])} | {pct(c['interval_early'], c['interval'])} | "
                     f"{c['right']} | {pct(c['right_ok'], c['right'])} |")
    lines.append(f"| **all** | {tot['interval']} | {pct(tot['interval_ok'], tot['interval'])} | "
                 f"{pct(tot['interval_late'], tot['interval'])} | {pct(tot['interval_early'], tot['interval'])} | "
                 f"{tot['right']} | {pct(tot['right_ok'], tot['right'])} |")
    if len(doc.get("rules", {})) > 1:
        lines += ["", "Every rule measured:", "", rules_markdown(doc)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map_dir")
    ap.add_argument("dataset")
    ap.add_argument("--evidence", nargs="+", required=True, metavar="LOG")
    ap.add_argument("--rules", nargs="+", metavar="RULE",
                    help="count, llr or llr:MIN_LLR (vis adapt --rule / --min-llr); default: llr count")
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    doc = check(args.map_dir, args.dataset, args.evidence, args.rules)
    print(markdown(doc))
    if args.out:
        provenance.write_json(args.out, {"run": provenance.finish(run), **doc})
    return 0


if __name__ == "__main__":
    sys.exit(main())
