"""The detection model on a real scene where nothing leaves: what a static scene shows about it.

    python scripts/evidence_static_scene.py --out FILE.json --work DIR [--data /work/shared/data/fox]

A scene of another kind than the synthetic store, without ground truth per object -- but a
static one: every point of the fox scene (instant-ngp's photos, poses from its transforms.json)
is there at every look, so each look's outcome is a sample of P(outcome | present) on real
photos, and every drop of a belief is a false departure. The frames are split into map
(even) and query (odd) images; the queries are given times on four later days (one session a
day; the photos have no times of their own) and the map an uninformative prior (30 days / 1 year,
every point background). Then ``presist localize --update`` with the shipped model, ``presist
calibrate --self`` over that log, and ``localize --update`` again with the self-calibrated model.
Per model: the share of looks of each outcome kind against the model's P(outcome | present), the
mean log likelihood ratio per look (> 0: the looks speak for presence), the share of observed
points whose belief at the last query time has fallen below the pruning threshold 0.25 (all of
them wrongly: nothing left), and the relocalization rows. Writes FILE.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from presist.persistence.atomic import atomic_write_text  # noqa: E402

if TYPE_CHECKING:
    from presist.mapping.persistent_map import PersistentMap

DAY = 86400.0


def fox_dataset(src: Path, out: Path, width: int = 540) -> Path:
    """All fox frames that exist, resized to ``width``: even frames map (t = 0 .. 10 s apart), odd
    frames queries on days 1-4 (one session each)."""
    import cv2

    from presist.mapping import dataset as D

    if (out / "dataset.json").exists():
        return out
    doc = json.loads((src / "transforms.json").read_text())
    W, H = int(doc["w"]), int(doc["h"])
    s = width / W
    h = round(H * s)
    cx, cy = (doc["cx"] + 0.5) * s - 0.5, (doc["cy"] + 0.5) * s - 0.5  # OpenCV pixel centres
    cam = D.Camera("fox", "OPENCV", width, h, [doc["fl_x"] * s, doc["fl_y"] * s, cx, cy, doc["k1"], doc["k2"],
                                               doc["p1"], doc["p2"]])
    frames = sorted((f for f in doc["frames"] if (src / f["file_path"]).is_file()), key=lambda f: f["file_path"])
    (out / "images").mkdir(parents=True, exist_ok=True)
    recs = []
    queries = frames[1::2]
    for i, f in enumerate(frames):
        name = Path(f["file_path"]).name
        img = cv2.imread(str(src / f["file_path"]))
        cv2.imwrite(str(out / "images" / name), cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA),
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        c2w = np.asarray(f["transform_matrix"], dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
        pose = np.linalg.inv(c2w)[:3]
        if i % 2 == 0:
            recs.append(D.ImageRecord(name, "map", 10.0 * i, "fox", "map", pose))
        else:
            j = queries.index(f)
            day = 1 + (4 * j) // len(queries)
            recs.append(D.ImageRecord(name, f"day{day}", day * DAY + 60.0 * j, "fox", "query", pose))
    D.write_dataset(out, "fox", [cam], recs)
    return out


def log_stats(pmap: PersistentMap, log: Path, t_end: float) -> dict[str, Any]:
    from presist.reloc.evidence import DetectionModel, read_log, replay
    from presist.reloc.evidence.fold import record_likelihoods

    contents = read_log(log)
    model = DetectionModel.from_dict(contents.header["detection_model"])
    outs, bins, llr, ids_all = [], [], [], []
    for r in contents.records:
        if "outcome_detected" not in r:
            continue
        ids, det, pm, pf, lr = record_likelihoods(r)
        outs.append(np.asarray(r["outcome_detected"] + r["outcome_missed"], np.int64))
        bins.append(np.asarray(r["bin_detected"] + r["bin_missed"], np.int64))
        llr.append(lr)
        ids_all.append(ids)
    out, b, lr = np.concatenate(outs), np.concatenate(bins), np.concatenate(llr)
    ids = np.unique(np.concatenate(ids_all))
    bank = replay(pmap, log)
    rows = pmap.rows_of(ids)
    s_end = bank.predict_clamped(t_end, rows)
    p1 = np.asarray(model.p_outcome["present"], np.float64).reshape(model.n_outcomes, -1)
    n_off = model.n_offsets
    kinds = {"inlier": range(0, n_off), "re-found": range(n_off, (len(model.distance_edges) + 1) * n_off),
             "only far descriptors": range((len(model.distance_edges) + 1) * n_off, (len(model.distance_edges) + 2) * n_off),
             "no keypoint": [model.n_outcomes - 1]}
    share = {}
    for k, idx in kinds.items():
        m = np.isin(out, list(idx))
        share[k] = {"observed": float(m.mean()), "model_present": float(p1[list(idx)][:, b].sum(0).mean())}
    return {"looks": int(out.size), "points": int(ids.size), "mean_log_lr": float(lr.mean()),
            "share_looks_speaking_for_presence": float((lr > 0).mean()),
            "pruned_share": float((s_end < 0.25).mean()), "mean_belief": float(s_end.mean()),
            "outcomes": share}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--data", default="/work/shared/data/fox", help="the fox photos (transforms.json, images/)")
    ap.add_argument("--work", required=True, metavar="DIR")
    ap.add_argument("--out", required=True, metavar="FILE.json")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    from presist.mapping import PersistentMap
    from presist.mapping.build import build_map
    from presist.mapping.dataset import load
    from presist.mapping.sfm import quiet_colmap
    from presist.reloc.evidence import DetectionModel, EvidenceUpdater
    from presist.reloc.evidence.selfcal import self_calibrate
    from presist.reloc.localize import LocalizeConfig
    from presist.reloc.results import localize_to_file

    evcal = __import__("evidence_calibration")
    quiet_colmap(False)
    run = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    t0 = time.perf_counter()
    work = Path(args.work)
    ds_dir = fox_dataset(Path(args.data), work / "fox")
    ds = load(ds_dir)
    mapdir = work / "map"
    if not (mapdir / "map.json").exists():
        build_map(ds, mapdir, None, {"sfm": {"poses": "known", "seed": 0}, "background_q25": 30 * DAY,
                                     "background_q75": 365.25 * DAY},
                  log=lambda s: None)
    pmap = PersistentMap.load(mapdir)
    t_end = max(im.time for im in ds.by_role("query"))
    doc: dict[str, Any] = {"scene": "fox (instant-ngp photos), static", "map_points": int(len(pmap.point_ids)),
                           "queries": len(ds.by_role("query")), "models": {}}
    models = {"shipped": DetectionModel()}
    for name in ("shipped", "self"):
        log, res = work / f"ev_{name}.jsonl", work / f"res_{name}.jsonl"
        if name == "self":
            mp = work / "model_self.json"
            if not mp.exists():
                atomic_write_text(mp, json.dumps(self_calibrate(pmap, work / "ev_shipped.jsonl").to_dict(), indent=1))
            models["self"] = DetectionModel.load(mp)
        if not res.exists():
            localize_to_file(mapdir, ds, res, LocalizeConfig(name=f"{name}+evidence"), feature_cache=work / "features",
                             evidence=lambda p, log=log, m=models[name]: EvidenceUpdater(p, log, m))
        rows = [json.loads(x) for x in res.read_text().splitlines() if x.strip()]
        doc["models"][name] = {"source": models[name].source, "evidence": log_stats(pmap, log, t_end),
                               "reloc": evcal.reloc_summary(rows)}
        if name == "self":
            doc["models"][name]["em"] = (models[name].counts or {}).get("em")
    doc["seconds"] = time.perf_counter() - t0
    doc["run"] = provenance.finish(run)
    atomic_write_text(args.out, json.dumps(doc, indent=1) + "\n")
    print(markdown(doc))
    return 0


def markdown(doc: dict[str, Any]) -> str:
    f = lambda v, s=".3f": "—" if v is None else format(v, s)  # noqa: E731
    lines = [f"Static scene: {doc['scene']}, {doc['map_points']} map points, {doc['queries']} queries.", "",
             "| model | looks | no keypoint: observed / P(·\\|present) | inlier: observed / P(·\\|present) | "
             "mean log LR per look | points below 0.25 at the end (all wrong) | mean belief | inlier ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in doc["models"].items():
        e = m["evidence"]
        nk, il = e["outcomes"]["no keypoint"], e["outcomes"]["inlier"]
        lines.append(f"| {name} | {e['looks']} | {f(nk['observed'])} / {f(nk['model_present'])} | "
                     f"{f(il['observed'])} / {f(il['model_present'])} | {f(e['mean_log_lr'])} | "
                     f"{100 * e['pruned_share']:.1f} % | {f(e['mean_belief'])} | {f(m['reloc']['inlier_ratio'])} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
