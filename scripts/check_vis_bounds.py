"""How often the censored lifetimes ``presist vis adapt`` derives from a map's evidence hold (measuring only).

``vis adapt`` reads no ground truth; this script does, to check its input: for every mask the
evidence bounds (``reloc.vis_adapt.evidence_bounds``, the same rule and defaults), the object's
true remaining life from tracks.jsonl (``removed`` minus the map image's time; never removed:
infinite), per context: how many bounds are interval- and right-censored and how many hold
(``lo < T <= hi``; right-censored: ``T > lo``); an interval bound fails *late* when the object had
left before the last query that "saw" it (a detection after it left: a false match, a
look-alike restocked in its slot, points that are not the object's), *early* when it was still
there at the first miss (an occlusion, a viewpoint the descriptors did not survive).

    python scripts/check_vis_bounds.py MAPDIR DATASET --evidence LOG [LOG ...] [--out docs/results/vis/bounds.json]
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


def check(map_dir: str, dataset: str, logs: list[str]) -> dict[str, Any]:
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.vis_adapt import evidence_bounds

    ds = load(dataset)
    pmap = PersistentMap.load(map_dir)
    b = evidence_bounds(pmap, ds, logs, log=lambda s: None)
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


def markdown(doc: dict[str, Any]) -> str:
    def pct(a: int, n: int) -> str:
        return "—" if not n else f"{100 * a / n:.0f} %"

    lines = ["| context | interval-censored | hold | fail late (seen after it left) | fail early | right-censored | hold |",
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
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("map_dir")
    ap.add_argument("dataset")
    ap.add_argument("--evidence", nargs="+", required=True, metavar="LOG")
    ap.add_argument("--out", metavar="FILE.json")
    args = ap.parse_args(argv)
    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    doc = check(args.map_dir, args.dataset, args.evidence)
    print(markdown(doc))
    if args.out:
        provenance.write_json(args.out, {"run": provenance.finish(run), **doc})
    return 0


if __name__ == "__main__":
    sys.exit(main())
