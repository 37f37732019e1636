"""Why the evidence loop records a miss, measured on a synthetic store's renderer truth.

    python scripts/evidence_occlusion.py MAPDIR DATASET --out occlusion.json [--feature-cache DIR]

Every query is localized as ``presist localize`` does (pruning at 0.25 with the map's filters, no
evidence folded in, so every query sees the same map) and searched after its pose as the evidence
step does (the detection model of the map, or ``--model``). Each **miss** is classified with the
ground truth -- never an input of the method: the point's object has **left** by the query time
(``tracks.jsonl``); or it is **present and occluded**: the renderer's mask of the query image,
in the 3x3 pixels around the point's projection under the query's ground-truth pose, does not
show the point's object (for a point on no tracked object: every pixel shows one), split into
occluders that are **unmapped** (no map point lies on them: a shopper, a cart, new stock) and
mapped ones (the coarse depth buffer missed them); or it is **present and in view** (a detector
miss). For the support test (``detect.neighbour_support``) the script writes the shares with
every miss recorded (``all``, today's loop) and with only the supported ones, for the model's
test and a grid of others; and how often one point is missed again within a session (the
correlation the session fold removes). Writes FILE.json (and prints a table).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from presist.persistence.atomic import atomic_write_text  # noqa: E402

CATS = ("gone", "occluded_unmapped", "occluded_mapped", "in_view")
GRID = [{"radius_px": r, "exclude_rel": e, "min_points": p, "min_share": s}
        for r in (24.0, 40.0, 64.0) for e in (0.0, 0.05) for p in (3, 6) for s in (0.05, 0.1, 0.2, 0.3)]


def collect(map_dir: str, dataset: str, feature_cache: str | None, model_path: str | None,
            limit: int | None = None) -> dict[str, Any]:
    """Per recorded observation of every localized query (detections and misses, before the
    support test): the arrays the shares are computed from."""
    from tqdm import tqdm

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.visibility import map_views, project, visibility
    from presist.reloc.evidence import DetectionModel, point_truth
    from presist.reloc.evidence.detect import graded_outcomes, neighbour_support, search_rows
    from presist.reloc.evidence.truth import front_tracks
    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics, select_queries

    pmap = PersistentMap.load(map_dir)
    ds = load(dataset)
    model = DetectionModel.load(model_path) if model_path else DetectionModel.of_map(pmap)
    if model.detector != "graded":
        raise SystemExit(f"evidence_occlusion: needs a graded detection model, got {model.detector!r}")
    truth = point_truth(pmap, ds)
    mapped_tracks = set(truth.track[truth.on_track].tolist())
    views = map_views(pmap.reconstruction, pmap.point_ids)
    loc = Localizer(pmap, LocalizeConfig(), feature_cache)
    map_from_gt = pmap.sim3.inverse()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("query", "row", "det", "cat", "support_uv", "session")}
    uv_all, xyz_all, z_all = [], [], []
    sessions: list[str] = []
    queries = select_queries(ds)[:limit] if limit else select_queries(ds)
    n_loc = 0
    for qi, im in enumerate(tqdm(queries, desc="occlusion", unit="img")):
        res = loc.localize_one(ds, im)
        if not res.success:
            continue
        n_loc += 1
        K, dist, size = query_intrinsics(pmap, ds, im)
        vis = visibility(pmap.xyz, views, np.asarray(res.cam_from_map), K, dist, size)
        det0 = np.zeros(len(pmap.xyz), bool)
        det0[res.inlier_rows] = True
        rows = np.concatenate([np.flatnonzero(det0), np.flatnonzero(vis.expected & ~det0)])
        is_inl = det0[rows]
        d, off = search_rows(vis.uv, rows, is_inl, loc.desc, res.keypoints, res.descriptors, model.radius_px,
                             res.inlier_rows, res.inlier_keypoints, with_offset=model.uses_offset)
        _, _, l1, l0 = graded_outcomes(model, vis, rows, is_inl, d, off if model.uses_offset else None)
        det = l1 >= l0
        # Ground truth: what is in front at the point's projection under the true pose.
        cam_gt = map_from_gt.transform_pose(im.cam_from_world)
        uv_gt, z_gt = project(np.asarray(pmap.xyz)[rows], cam_gt, K, dist)
        tracks, inside = front_tracks(ds, im.name, uv_gt)
        own = truth.track[rows]
        own_seen = (tracks == own[:, None]).any(axis=1) & inside & (z_gt > 0)
        present = truth.present(im.time)[rows]
        front = tracks[:, tracks.shape[1] // 2]
        cat = np.full(rows.size, 3, np.int64)  # in view
        occl = present & ~own_seen
        unmapped = np.array([f not in mapped_tracks for f in front], bool)
        cat[occl & unmapped] = 1
        cat[occl & ~unmapped] = 2
        cat[~present] = 0
        cols["query"].append(np.full(rows.size, qi))
        cols["row"].append(rows)
        cols["det"].append(det)
        cols["cat"].append(cat)
        cols["session"].append(np.full(rows.size, len(sessions)))
        sessions.append(str(im.session))
        uv_all.append(vis.uv[rows])
        xyz_all.append(np.asarray(pmap.xyz)[rows])
        z_all.append(vis.depth[rows])
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items() if k != "support_uv"}
    out["uv"], out["xyz"], out["depth"] = uv_all, xyz_all, z_all
    out["det_list"] = [d for d in cols["det"]]
    out["meta"] = {"map": str(map_dir), "dataset": str(dataset), "model": model.source, "queries": len(queries),
                   "localized": n_loc, "session_names": sessions}
    out["model_support"] = model.support
    out["_neighbour_support"] = neighbour_support
    return out


def shares(cat: np.ndarray) -> dict[str, Any]:
    n = int(cat.size)
    return {"n": n, **{c: (float((cat == i).mean()) if n else None) for i, c in enumerate(CATS)}}


def evaluate(data: dict[str, Any], rules: list[dict[str, Any]]) -> dict[str, Any]:
    ns = data["_neighbour_support"]
    det, cat = data["det"].astype(bool), data["cat"]
    miss = ~det
    doc: dict[str, Any] = {"misses_all": shares(cat[miss]), "detections": shares(cat[det]), "rules": []}
    n_gone = int((miss & (cat == 0)).sum())
    # support per observation, once per distinct (radius, exclude)
    cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
    for rule in rules:
        key = (rule["radius_px"], rule["exclude_rel"])
        if key not in cache:
            n, h = [], []
            for uv, xyz, z, d in zip(data["uv"], data["xyz"], data["depth"], data["det_list"]):
                s = ns(uv, xyz, z, d, *key)
                n.append(s.n)
                h.append(s.n_detected)
            cache[key] = (np.concatenate(n), np.concatenate(h))
        n, h = cache[key]
        ok = (n >= rule["min_points"]) & (h >= rule["min_share"] * n)
        kept = miss & ok
        r = {"rule": rule, "misses_kept": shares(cat[kept]), "kept_share": float(kept.sum() / max(miss.sum(), 1)),
             "gone_recall": float((kept & (cat == 0)).sum() / max(n_gone, 1)),
             "occluded_unmapped_dropped": float(1 - (kept & (cat == 1)).sum() / max((miss & (cat == 1)).sum(), 1))}
        doc["rules"].append(r)
    return doc


def repeats(data: dict[str, Any]) -> dict[str, Any]:
    """Misses of one point within one session: how many, and how often they agree with the
    session's first look (the correlation the session fold treats as one observation)."""
    names = data["meta"]["session_names"]
    sess = np.array([names[i] for i in data["session"].astype(int)])
    miss = ~data["det"].astype(bool)
    keys = np.char.add(np.char.add(sess.astype(str), "|"), data["row"].astype(str))
    _, inv, cnt = np.unique(keys, return_inverse=True, return_counts=True)
    _, inv_m, cnt_m = np.unique(keys[miss], return_inverse=True, return_counts=True)
    # P(miss at a later look | missed at an earlier look of the same session) vs the overall miss rate
    order = np.lexsort((data["query"], keys))
    k, m = keys[order], miss[order]
    same = k[1:] == k[:-1]
    prev_m, next_m = m[:-1][same], m[1:][same]
    return {"looks_per_point_session": float(cnt.mean()), "misses_per_missed_point_session": float(cnt_m.mean()),
            "p_miss": float(miss.mean()), "p_miss_after_miss": float(next_m[prev_m].mean()) if prev_m.any() else None,
            "p_miss_after_detection": float(next_m[~prev_m].mean()) if (~prev_m).any() else None,
            "by_category": {c: float(next_m[prev_m & (data["cat"][order][1:][same] == i)].mean())
                            if (prev_m & (data["cat"][order][1:][same] == i)).any() else None
                            for i, c in enumerate(CATS)}}


def markdown(doc: dict[str, Any]) -> str:
    lines = ["| misses recorded | n | gone | present, occluded (unmapped) | present, occluded (mapped) | present, in view | gone kept |",
             "|---|---|---|---|---|---|---|"]

    def row(name: str, s: dict[str, Any], recall: float | None) -> str:
        f = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
        return f"| {name} | {s['n']} | " + " | ".join(f(s[c]) for c in CATS) + f" | {f(recall)} |"

    lines.append(row("all (no support test)", doc["misses_all"], 1.0))
    if doc.get("model_rule"):
        m = doc["model_rule"]
        lines.append(row("supported (the model's test)", m["misses_kept"], m["gone_recall"]))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("map", metavar="MAPDIR")
    ap.add_argument("dataset", metavar="DATASET", help="a synthetic store (masks, tracks.jsonl, query poses)")
    ap.add_argument("--out", required=True, metavar="FILE.json")
    ap.add_argument("--feature-cache", metavar="DIR")
    ap.add_argument("--model", metavar="JSON", help="detection model (default: the map's)")
    ap.add_argument("--limit", type=int, help="only the first N queries (time order)")
    ap.add_argument("--no-grid", action="store_true", help="only the model's own support test")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    t0 = time.perf_counter()
    data = collect(args.map, args.dataset, args.feature_cache, args.model, args.limit)
    rules = [] if args.no_grid else list(GRID)
    if data["model_support"]:
        rules = [data["model_support"], *rules]
    doc = evaluate(data, rules)
    if data["model_support"]:
        doc["model_rule"] = doc["rules"][0]
    doc["repeats"] = repeats(data)
    doc["meta"] = {**data["meta"], "seconds": time.perf_counter() - t0}
    doc.pop("session_names", None)
    doc["meta"].pop("session_names", None)
    doc["run"] = provenance.finish(run)
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    print(markdown(doc), end="")
    best = sorted(doc["rules"], key=lambda r: -r["occluded_unmapped_dropped"] * r["gone_recall"])[:5]
    for r in best:
        print(r["rule"], "kept", round(r["kept_share"], 3), "gone recall", round(r["gone_recall"], 3),
              "occl-unmapped dropped", round(r["occluded_unmapped_dropped"], 3), "shares", r["misses_kept"])
    print(f"evidence_occlusion: {data['meta']['localized']} localized queries -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
