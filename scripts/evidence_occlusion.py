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
miss). The shares are written for every miss the search records without a support test
(``all``: the loop before this test), with the model's support test (``detect.supported``: no
map point within R px nearer by more than TOL) and a grid of other R / TOL, and -- the
alternative that was measured and not taken -- with misses kept only where at least a share of
the point's image neighbours on other objects were re-found (``share`` rules). Also: how often
one point is missed again within a session (the correlation the session fold removes). Writes
FILE.json (and prints a table).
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
DEPTH_GRID = [{"radius_px": r, "depth_tol": t} for r in (6.0, 12.0, 24.0, 40.0) for t in (0.1, 0.25, 0.5)]
SHARE_GRID = [{"radius_px": r, "exclude_rel": e, "min_points": p, "min_share": s}
              for r in (24.0, 64.0) for e in (0.0, 0.05) for p in (3,) for s in (0.05, 0.2)]


def neighbour_support(uv: np.ndarray, xyz: np.ndarray, depth: np.ndarray, detected: np.ndarray, radius_px: float,
                      exclude_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """(neighbours, re-found neighbours) per searched row: the other searched rows within
    radius_px in the image and farther than exclude_rel x depth in 3D (the ``share`` rules)."""
    from scipy.spatial import cKDTree

    n = len(uv)
    cnt, hit = np.zeros(n), np.zeros(n)
    if n < 2:
        return cnt, hit
    pairs = cKDTree(uv).query_pairs(float(radius_px), output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        far = np.linalg.norm(xyz[i] - xyz[j], axis=1) > exclude_rel * np.minimum(depth[i], depth[j])
        i, j = i[far], j[far]
        cnt += np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
        hit += np.bincount(i, weights=detected[j], minlength=n) + np.bincount(j, weights=detected[i], minlength=n)
    return cnt, hit


def collect(map_dir: str, dataset: str, feature_cache: str | None, model_path: str | None,
            rules: list[dict[str, Any]], limit: int | None = None) -> dict[str, Any]:
    """Per recorded observation of every localized query (detections and misses, before the
    support test): the arrays the shares are computed from."""
    from tqdm import tqdm

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.visibility import map_views, project, visibility
    from presist.reloc.evidence import DetectionModel, point_truth
    from presist.reloc.evidence.detect import graded_outcomes, nearer_nearby, search_rows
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
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("query", "row", "det", "cat", "support_uv", "session", "outcome",
                                                            "depth_gt")}
    uv_all, xyz_all, z_all = [], [], []
    depth_ok: list[list[np.ndarray]] = [[] for _ in rules]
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
        rows = np.concatenate([np.flatnonzero(det0), np.flatnonzero(vis.expected & ~det0)])  # no support test
        is_inl = det0[rows]
        d, off = search_rows(vis.uv, rows, is_inl, loc.desc, res.keypoints, res.descriptors, model.radius_px,
                             res.inlier_rows, res.inlier_keypoints, with_offset=model.uses_offset)
        oc, _, l1, l0 = graded_outcomes(model, vis, rows, is_inl, d, off if model.uses_offset else None)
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
        for k, rule in enumerate(rules):
            flags = np.ones(rows.size, bool)
            flags[~is_inl] = ~nearer_nearby(vis.uv, vis.depth, vis.in_image, rows[~is_inl], rule["radius_px"],
                                            rule["depth_tol"])
            depth_ok[k].append(flags)
        cols["outcome"].append(oc)
        cols["depth_gt"].append(z_gt)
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
    out["depth_ok"] = [np.concatenate(v) for v in depth_ok]
    out["model_support"] = model.support
    return out


def shares(cat: np.ndarray) -> dict[str, Any]:
    n = int(cat.size)
    return {"n": n, **{c: (float((cat == i).mean()) if n else None) for i, c in enumerate(CATS)}}


def _rule_row(rule: dict[str, Any], kept: np.ndarray, miss: np.ndarray, cat: np.ndarray) -> dict[str, Any]:
    n = {c: int((miss & (cat == i)).sum()) for i, c in enumerate(CATS)}
    return {"rule": rule, "misses_kept": shares(cat[kept]), "kept_share": float(kept.sum() / max(miss.sum(), 1)),
            "recall": {c: float((kept & (cat == i)).sum() / max(n[c], 1)) for i, c in enumerate(CATS)},
            "gone_recall": float((kept & (cat == 0)).sum() / max(n["gone"], 1))}


def evaluate(data: dict[str, Any], depth_rules: list[dict[str, Any]], share_rules: list[dict[str, Any]]) -> dict[str, Any]:
    det, cat = data["det"].astype(bool), data["cat"]
    miss = ~det
    doc: dict[str, Any] = {"misses_all": shares(cat[miss]), "detections": shares(cat[det]),
                           "depth_rules": [], "share_rules": []}
    for rule, ok in zip(depth_rules, data["depth_ok"]):
        doc["depth_rules"].append(_rule_row(rule, miss & ok, miss, cat))
    for rule in share_rules:
        n, h = [], []
        for uv, xyz, z, d in zip(data["uv"], data["xyz"], data["depth"], data["det_list"]):
            c, k = neighbour_support(uv, xyz, z, d.astype(np.float64), rule["radius_px"], rule["exclude_rel"])
            n.append(c)
            h.append(k)
        n, h = np.concatenate(n), np.concatenate(h)
        ok = (n >= rule["min_points"]) & (h >= rule["min_share"] * n)
        doc["share_rules"].append(_rule_row(rule, miss & ok, miss, cat))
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
    ap.add_argument("--dump", metavar="FILE.npz", help="also write the per-observation arrays (for analysis)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    t0 = time.perf_counter()
    from presist.reloc.evidence import DetectionModel
    from presist.mapping import PersistentMap

    model = DetectionModel.load(args.model) if args.model else DetectionModel.of_map(PersistentMap.load(args.map))
    depth_rules = ([model.support] if model.support else []) + ([] if args.no_grid else DEPTH_GRID)
    data = collect(args.map, args.dataset, args.feature_cache, args.model, depth_rules, args.limit)
    if args.dump:
        np.savez_compressed(args.dump, **{k: data[k] for k in ("query", "row", "det", "cat", "session", "outcome")},
                            uv=np.concatenate(data["uv"]), xyz=np.concatenate(data["xyz"]),
                            depth=np.concatenate(data["depth"]))
    doc = evaluate(data, depth_rules, [] if args.no_grid else SHARE_GRID)
    if model.support:
        doc["model_rule"] = doc["depth_rules"][0]
    doc["repeats"] = repeats(data)
    doc["meta"] = {**data["meta"], "seconds": time.perf_counter() - t0}
    doc.pop("session_names", None)
    doc["meta"].pop("session_names", None)
    doc["run"] = provenance.finish(run)
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    print(markdown(doc), end="")
    for r in doc["depth_rules"] + doc["share_rules"]:
        print(r["rule"], "kept", round(r["kept_share"], 3), "recall", {k: round(v, 3) for k, v in r["recall"].items()},
              "gone share", round(r["misses_kept"]["gone"] or 0, 3))
    print(f"evidence_occlusion: {data['meta']['localized']} localized queries -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
