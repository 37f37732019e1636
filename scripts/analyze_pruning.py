"""Where do the 2D-3D outliers of a demo come from, and which ones does pruning remove?

    python scripts/analyze_pruning.py DEMO_DIR [--threshold 0.25] [--max-error 8] [--out FILE.json]

Needs a finished ``presist demo`` directory (dataset with ground truth, ``map_table``,
``map_oracle``, cached query features). For every query it matches like ``presist localize``,
then labels each correspondence with ground truth:

* the point's object: the track whose vote set the point's prior in the oracle map, by the
  map's own rule (``mapping.association``: weighted log-median over the observations, background
  observations voting the background prior), or ``structure`` (floor, walls, ceiling: the
  background prior won) — its context from ``tracks.jsonl``;
* whether that object is still in the store at the query time (``tracks.jsonl``);
* whether the correspondence is a true inlier: reprojection error under the query's
  ground-truth pose below ``--max-error`` pixels.

Prints one markdown table: per context, the share of correspondences, their true-inlier rate,
how many are on departed objects, and the fraction each prior prunes; ``--out FILE.json`` also
saves the counts with the command, date and machine (the docs' table is rendered from that file).
"""
from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import provenance  # noqa: E402

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap


def point_tracks(pmap: PersistentMap, ds: Dataset) -> list[str | None]:
    """Each map point's object under the map's own association rule (None: structure).

    Re-runs ``mapping.association.associate`` with ``pmap``'s priors file and background prior
    (the oracle map: the true per-track priors) and takes the object of the observation whose
    vote set the point's prior (``Association.owner_obs``); refuses a map whose stored priors
    this does not reproduce (built by another rule or from another priors file).
    """
    from presist.mapping.association import associate, observations_from_reconstruction
    from presist.mapping.build import read_prior_map

    names = [im.name for im in ds.by_role("map")]
    obs = observations_from_reconstruction(pmap.reconstruction, None, names)
    if not np.array_equal(obs.point_ids, pmap.point_ids):
        raise SystemExit(f"{pmap.root}: the reconstruction's points are not the map's points")
    path = Path(pmap.meta["priors"]["path"])
    if not path.exists():  # a demo directory moved since: the file of that name beside the map
        path = Path(pmap.root).parent / path.name
    priors, _ = read_prior_map(path, ds)
    bg = pmap.meta["background_prior"]
    has_masks = ds.has_masks("map")
    masks = [ds.load_mask(n) if has_masks else None for n in names]
    res = associate(obs, masks, priors, (bg["q25"], bg["q75"]))
    if not (np.allclose(res.q25, pmap.q25, rtol=1e-9) and np.allclose(res.q75, pmap.q75, rtol=1e-9)):
        raise SystemExit(f"{pmap.root}: re-running the association does not give the map's priors "
                         "(a map built by another rule?); rebuild it")
    out: list[str | None] = []
    for j in res.owner_obs.tolist():
        mid = int(res.mask_ids[j]) if j >= 0 else 0
        if mid == 0:
            out.append(None)
            continue
        inst = ds.instances(names[int(obs.image_idx[j])])
        out.append(inst[mid].track if mid in inst else None)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path)
    ap.add_argument("--threshold", type=float, default=0.25)
    ap.add_argument("--max-error", type=float, default=8.0)
    ap.add_argument("--out", type=Path, metavar="FILE.json",
                    help="also write the per-context counts, command, date and machine to this JSON file")
    a = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load
    from presist.mapping.features import descriptors_to_float
    from presist.reloc.localize import Localizer

    ds = load(a.demo / "dataset")
    maps = {s: PersistentMap.load(a.demo / f"map_{s}") for s in ("table", "oracle")}
    if not np.array_equal(maps["table"].point_ids, maps["oracle"].point_ids):
        raise SystemExit("map_table and map_oracle have different points (not one shared reconstruction)")
    pmap = maps["table"]
    tracks = ds.tracks
    owner = point_tracks(maps["oracle"], ds)
    ctx = np.array(["structure" if t is None else tracks[t].context for t in owner])
    loc = Localizer(pmap, {"prune": {"enabled": False}}, feature_cache=a.demo / "query_features")
    K = ds.cameras[ds.by_role("query")[0].camera].K()

    acc: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    n_queries = 0
    for im in ds.by_role("query"):
        kp, qd = loc.features(ds, im.name)
        m = loc.map_matcher.match_whole(descriptors_to_float(qd))
        X = pmap.xyz[m.map_idx]
        if pmap.sim3 is not None:  # SfM maps: into the ground-truth frame of the query poses
            X = pmap.sim3.apply(X)
        P = im.cam_from_world
        Xc = X @ P[:, :3].T + P[:, 3]
        uv = Xc[:, :2] / Xc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        inlier = (Xc[:, 2] > 0) & (np.linalg.norm(uv - kp[m.query_idx], axis=1) < a.max_error)
        gone = np.array([
            owner[j] is not None and tracks[owner[j]].first_seen_absent is not None
            and tracks[owner[j]].first_seen_absent <= im.time for j in m.map_idx
        ], dtype=bool)
        pruned = {s: pm.survival(im.time)[m.map_idx] < a.threshold for s, pm in maps.items()}
        n_queries += 1
        for c in np.unique(ctx[m.map_idx]):
            sel = ctx[m.map_idx] == c
            d = acc[c]
            d["n"] += sel.sum()
            d["inl"] += (sel & inlier).sum()
            d["gone"] += (sel & gone).sum()
            for s in maps:
                d[f"pr_{s}"] += (sel & pruned[s]).sum()
                d[f"pr_{s}_out"] += (sel & pruned[s] & ~inlier).sum()
            d["out"] += (sel & ~inlier).sum()
    total = sum(d["n"] for d in acc.values())
    tot_out = sum(d["out"] for d in acc.values())
    print(f"{n_queries} queries, {total / n_queries:.0f} correspondences per query, "
          f"{100 * (1 - tot_out / total):.1f} % true inliers (ground-truth pose, {a.max_error:g} px)\n")
    print("| point on | share of corr. | true inliers | on departed objects | share of all outliers "
          "| pruned (table) | pruned (oracle) | outliers pruned (oracle) |")
    print("|---|---|---|---|---|---|---|---|")
    for c, d in sorted(acc.items(), key=lambda kv: -kv[1]["n"]):
        n = d["n"]
        print(f"| {c} | {100 * n / total:.1f} % | {100 * d['inl'] / n:.1f} % | {100 * d['gone'] / n:.1f} % | "
              f"{100 * d['out'] / tot_out:.1f} % | {100 * d['pr_table'] / n:.1f} % | {100 * d['pr_oracle'] / n:.1f} % | "
              f"{100 * d['pr_oracle_out'] / max(d['out'], 1):.1f} % |")
    if a.out is not None:
        provenance.write_json(a.out, {
            "run": provenance.finish(run_meta), "demo": a.demo.name, "threshold": a.threshold,
            "max_error_px": a.max_error, "queries": n_queries, "correspondences": float(total),
            "outliers": float(tot_out),
            "contexts": {c: {k: float(v) for k, v in d.items()} for c, d in acc.items()}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
