"""``presist calibrate``: the detection model's rates (P_M, P_F, outcome likelihoods) measured on a
synthetic store's ground truth, from queries localized without pruning."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.visibility import VisibilityConfig, map_views, visibility

from .detect import search_rows, supported
from .model import DETECTORS, RATE_HI, RATE_LO, DetectionModel, EvidenceError
from .truth import point_truth

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap
    from presist.reloc.localize import LocalizeConfig


def calibrate(pmap: PersistentMap, ds: Dataset, localize_conf: LocalizeConfig | dict[str, Any] | None = None, feature_cache: str | os.PathLike | None = None,
              vis_conf: VisibilityConfig | dict[str, Any] | None = None, base: DetectionModel | None = None,
              min_count: int = 50, progress: bool | None = None, detector: str | None = None,
              max_distance: float | None = None) -> DetectionModel:
    """P_M per bin = share of present, expected-visible points that are not detected; P_F = share
    of departed, expected-visible points that are detected, over the dataset's queries localized
    without pruning (ground truth from tracks.jsonl). Bins with < ``min_count`` samples take the
    overall rate.

    ``detector`` (default: ``base``'s): ``"inlier"`` or ``"guided"``. For ``"guided"`` without a
    given ``max_distance`` the descriptor threshold is calibrated too: the one (on a 0.02 grid)
    that maximizes Youden's J = (1 - P_M) - P_F over all expected-visible pairs, i.e. the best
    separation of present from departed points; ``counts["curve"]`` holds P_M / P_F over the
    grid and ``counts["no_keypoint_present"]`` per bin the share of present points with no query
    keypoint in the window at all (they can never be re-found: the floor of P_M)."""
    from tqdm import tqdm

    from presist.reloc.localize import LocalizeConfig, Localizer, query_intrinsics, select_queries
    from presist.reloc.pruning import PruneConfig

    base = base or DetectionModel()
    detector = detector or base.detector
    if detector not in DETECTORS:
        raise EvidenceError(f"calibrate: detector must be one of {DETECTORS}, got {detector!r}")
    conf = LocalizeConfig.from_dict(localize_conf)
    conf = LocalizeConfig.from_dict({**conf.to_dict(), "prune": PruneConfig(enabled=False)})
    truth = point_truth(pmap, ds)
    loc = Localizer(pmap, conf, feature_cache)
    views = map_views(pmap.reconstruction, pmap.point_ids)
    shape = (len(base.angle_edges) - 1, len(base.scale_edges) - 1)
    use_off = detector == "graded" and base.n_offsets > 1  # base: only its bin edges are used
    # Per expected-visible (point, query) pair: bin, present?, and the detection distance
    # (0 for an inlier, else the nearest descriptor in the window, inf: no keypoint in it).
    bins_all, present_all, dist_all, inl_all, off_all, row_all, sess_all = [], [], [], [], [], [], []
    n_q = 0
    sessions: list[str] = []
    disable = None if progress is None else not progress
    for im in tqdm(select_queries(ds), desc="calibrate", unit="img", disable=disable):
        res = loc.localize_one(ds, im)
        if not res.success:
            continue
        n_q += 1
        K, dist, size = query_intrinsics(pmap, ds, im)
        vis = visibility(pmap.xyz, views, np.asarray(res.cam_from_map), K, dist, size, vis_conf)
        e = np.flatnonzero(vis.expected)
        inl = np.isin(e, res.inlier_rows)
        if detector != "inlier":  # the points the evidence step searches: inliers and the supported rest
            keep = inl | supported(base, vis, e)
            e, inl = e[keep], inl[keep]
        if detector in ("guided", "graded"):
            d, off = search_rows(vis.uv, e, inl, loc.desc, res.keypoints, res.descriptors,
                                 base.radius_px, res.inlier_rows, res.inlier_keypoints, with_offset=use_off)
        else:  # inliers only: no search
            d, off = np.where(inl, 0.0, np.inf), np.full(e.size, np.inf)
        ai, si = base.bins(vis.angle_deg[e], vis.scale[e])
        bins_all.append(ai * shape[1] + si)
        present_all.append(truth.present(im.time)[e])
        dist_all.append(d)
        inl_all.append(inl)
        off_all.append(off)
        row_all.append(e)
        sess_all.append(np.full(e.size, n_q - 1))  # query index; its session below
        sessions.append(str(im.session))
    if n_q == 0 or sum(b.size for b in bins_all) == 0:
        raise EvidenceError(f"{ds.root}: no localized query with expected-visible points; cannot calibrate")
    b, pres, d = np.concatenate(bins_all), np.concatenate(present_all), np.concatenate(dist_all)
    inl, off = np.concatenate(inl_all), np.concatenate(off_all)
    counts: dict[str, Any] = {}
    n_bins = int(np.prod(shape))
    p_outcome = None
    if detector == "graded":
        # Laplace-smoothed outcome shares per bin; a bin with < min_count pairs of a class takes
        # that class's shares over all bins.
        out = base.outcomes(inl, d, off if use_off else None)
        p_outcome, oc = {}, {}
        for name, m in (("present", pres), ("departed", ~pres)):
            n = np.zeros((base.n_outcomes, n_bins))
            np.add.at(n, (out[m], b[m]), 1)
            tot = n.sum(0)
            share = (n + 1) / (tot + base.n_outcomes)
            overall = (n.sum(1) + 1) / (tot.sum() + base.n_outcomes)
            share = np.where(tot >= min_count, share, overall[:, None])
            p_outcome[name] = np.round(np.clip(share, RATE_LO, RATE_HI), 4).reshape(base.n_outcomes, *shape).tolist()
            oc[name] = n.astype(np.int64).reshape(base.n_outcomes, *shape).tolist()
        counts["outcomes"] = oc
    if detector in ("guided", "graded"):
        if max_distance is None:
            grid = np.round(np.arange(0.1, 1.01, 0.02), 2)
            p_m = np.array([(d[pres] > g).mean() if pres.any() else 1.0 for g in grid])
            p_f = np.array([(d[~pres] <= g).mean() if (~pres).any() else 0.0 for g in grid])
            max_distance = float(grid[int(np.argmax((1 - p_m) - p_f))])
            counts["curve"] = {"max_distance": grid.tolist(), "p_miss": np.round(p_m, 4).tolist(),
                               "p_false": np.round(p_f, 4).tolist()}
        detected = inl | (d <= max_distance)
        nokp = np.bincount(b[pres & np.isinf(d)], minlength=n_bins).reshape(shape)
    else:
        detected = inl
    if detector == "graded":  # the kind the evidence step records under the tables just calibrated
        po = {k: np.asarray(v, np.float64).reshape(base.n_outcomes, -1) for k, v in p_outcome.items()}
        kind = po["present"][out, b] >= po["departed"][out, b]
    else:
        kind = detected
    rho = session_correlation(np.concatenate(row_all), np.concatenate(sess_all), np.array(sessions), pres, kind)
    counts["session_rho_pairs"] = rho[1]
    n_vis = np.bincount(b[pres], minlength=n_bins).reshape(shape)
    n_miss = np.bincount(b[pres & ~detected], minlength=n_bins).reshape(shape)
    gone_vis, gone_det = int((~pres).sum()), int((~pres & detected).sum())
    overall = (n_miss.sum() + 1) / (n_vis.sum() + 2)
    table = np.where(n_vis >= min_count, (n_miss + 1) / (n_vis + 2), overall)
    p_false = (gone_det + 1) / (gone_vis + 2)
    if detector in ("guided", "graded"):
        counts["no_keypoint_present"] = np.round(nokp / np.maximum(n_vis, 1), 4).tolist()
    extra = {"detector": detector, "radius_px": base.radius_px, "support": base.support if detector != "inlier" else None,
             "session_rho": rho[0],
             "max_distance": float(max_distance if max_distance is not None else base.max_distance),
             "distance_edges": list(base.distance_edges),
             "offset_edges": list(base.offset_edges) if detector == "graded" else [], "p_outcome": p_outcome}
    return DetectionModel(
        angle_edges=list(base.angle_edges), scale_edges=list(base.scale_edges),
        p_miss=np.round(np.clip(table, RATE_LO, RATE_HI), 4).tolist(),
        p_false=float(np.round(np.clip(p_false, RATE_LO, RATE_HI), 4)),
        source=f"calibrated on {ds.root} ({ds.name}), {n_q} localized queries, ground truth tracks.jsonl, "
               f"detector {detector}",
        counts={"visible_present": n_vis.tolist(), "missed_present": n_miss.tolist(),
                "visible_departed": gone_vis, "inlier_departed": gone_det, "p_miss_overall": float(overall),
                "queries": n_q, **counts},
        **extra,
    )


def session_correlation(rows: np.ndarray, query: np.ndarray, sessions: np.ndarray, present: np.ndarray,
                        kind: np.ndarray) -> tuple[float | None, int]:
    """(correlation, pairs): the correlation of the recorded kind (detection = 1) of consecutive
    looks at one present point within one session (``query``: each look's query index in time
    order, ``sessions``: each query's session), clipped to [0, 1]; None without pairs."""
    sess = sessions[query]
    order = np.lexsort((query, rows, sess))
    r, s, q, p, k = rows[order], sess[order], query[order], present[order], kind[order]
    pair = (r[1:] == r[:-1]) & (s[1:] == s[:-1]) & (q[1:] != q[:-1]) & p[1:] & p[:-1]
    if pair.sum() < 2:
        return None, int(pair.sum())
    a, c = k[:-1][pair].astype(np.float64), k[1:][pair].astype(np.float64)
    if a.std() == 0 or c.std() == 0:
        return None, int(pair.sum())
    return float(np.round(np.clip(np.corrcoef(a, c)[0, 1], 0.0, 1.0), 3)), int(pair.sum())


def write_model_to_map(map_dir: str | os.PathLike, model: DetectionModel) -> None:
    from presist.persistence.atomic import atomic_write_text

    mj = Path(map_dir) / "map.json"
    meta = json.loads(mj.read_text())
    meta["detection_model"] = model.to_dict()
    atomic_write_text(mj, json.dumps(meta, indent=2) + "\n")


# ----------------------------------------------------------------------------- CLI: presist calibrate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAPDIR", help="map directory from presist map, built on a store with ground truth (or, with --self, any map)")
    parser.add_argument("dataset", metavar="DATASET", nargs="?",
                        help="a dataset with ground truth (tracks.jsonl, query poses); not with --self")
    parser.add_argument("--self", dest="self_cal", action="store_true",
                        help="no ground truth: fit the graded outcome tables by EM over --evidence LOG jointly with the "
                             "points' states (presist.reloc.evidence.selfcal)")
    parser.add_argument("--evidence", metavar="LOG", help="--self: an evidence log of this map (presist localize --update)")
    parser.add_argument("--max-iter", type=int, default=200, help="--self: EM iterations at most (200)")
    parser.add_argument("--prior-strength", type=float, default=0.0, metavar="K",
                        help="--self: a Dirichlet prior centred on the log's model, K pseudo-looks per bin and class "
                             "(default 0: none)")
    parser.add_argument("--fit-hazard", action="store_true",
                        help="--self: fit one factor on the map prior's hazard jointly (default: the map's prior as is)")
    parser.add_argument("--out", metavar="MODEL_JSON", help="write the detection model here")
    parser.add_argument("--write-map", action="store_true", help="store the model in MAPDIR/map.json (detection_model)")
    parser.add_argument("--feature-cache", metavar="DIR", help="query SIFT cache (as presist localize)")
    parser.add_argument("--min-count", type=int, default=50, help="bins with fewer samples take the overall rate (50)")
    parser.add_argument("--detector", choices=DETECTORS, default="graded",
                        help="graded (default): likelihoods per outcome of the search near the projection; guided: "
                             "inlier or re-found within --max-distance; inlier: an inlier of the final pose only (presist 0.1.0's detector)")
    parser.add_argument("--max-distance", type=float, metavar="D",
                        help="guided: descriptor distance threshold (default: calibrated, best Youden J)")
    parser.add_argument("--radius-px", type=float, metavar="PX",
                        help="guided/graded: search window radius around the projection (default: the built-in model's, 3)")
    parser.add_argument("--support", metavar="PX,TOL",
                        help="graded/guided: search only points with no map point within PX pixels nearer by more than "
                             "TOL (relative depth); 'off' = every expected-visible point (default: the built-in model's)")
    parser.add_argument("--offset-edges", metavar="PX,PX,...",
                        help="graded: split every outcome with a keypoint by its offset from the projection at these "
                             "pixel edges ('' = no offset bins; default: the built-in model's)")


def _calibration_base(args: argparse.Namespace) -> DetectionModel | None:
    """The bins the CLI's options ask for (only the edges of the base model are used)."""
    if args.radius_px is None and args.offset_edges is None and getattr(args, "support", None) is None:
        return None
    d: dict[str, Any] = {}
    if getattr(args, "support", None) is not None:
        if args.support.strip().lower() == "off":
            d["support"] = None
        else:
            try:
                r, tol = (float(x) for x in args.support.split(","))
            except ValueError:
                raise EvidenceError(f"--support: PX,TOL (e.g. 24,0.25) or off, got {args.support!r}") from None
            d["support"] = {"radius_px": r, "depth_tol": tol}
    if args.radius_px is not None:
        d["radius_px"] = args.radius_px
    if args.offset_edges is not None:
        try:
            d["offset_edges"] = [float(x) for x in args.offset_edges.split(",") if x.strip()]
        except ValueError:
            raise EvidenceError(f"--offset-edges: comma-separated pixel offsets, got {args.offset_edges!r}") from None
        # The built-in outcome tables need not fit other edges; the base's own tables are unused.
        d.update(detector="guided", p_outcome=None)
    return DetectionModel(**d)


def run(args: argparse.Namespace) -> int:
    from presist.mapping import PersistentMap
    from presist.mapping.dataset import DatasetError, load

    try:
        pmap = PersistentMap.load(args.map)
        if args.self_cal:
            if args.dataset is not None or not args.evidence:
                raise EvidenceError("--self calibrates from the map's own evidence: presist calibrate --self MAPDIR "
                                    "--evidence LOG (no DATASET)")
            from .selfcal import self_calibrate

            model = self_calibrate(pmap, args.evidence, min_count=args.min_count, max_iter=args.max_iter,
                                   prior_strength=args.prior_strength, fit_hazard=args.fit_hazard)
        else:
            if args.dataset is None:
                raise EvidenceError("DATASET (with ground truth) is needed; without ground truth use "
                                    "presist calibrate --self MAPDIR --evidence LOG")
            if args.evidence:
                raise EvidenceError("--evidence is for --self (the ground-truth calibration localizes DATASET itself)")
            model = calibrate(pmap, load(args.dataset), feature_cache=args.feature_cache, min_count=args.min_count,
                              detector=args.detector, max_distance=args.max_distance,
                              base=_calibration_base(args))
    except (DatasetError, EvidenceError, ValueError) as e:
        print(f"presist calibrate: {e}", file=sys.stderr)
        return 2
    doc = json.dumps(model.to_dict(), indent=2) + "\n"
    if args.out:
        from presist.persistence.atomic import atomic_write_text

        atomic_write_text(args.out, doc)
    if args.write_map:
        write_model_to_map(args.map, model)
    c = model.counts or {}
    if "em" in c:
        em = c["em"]
        print(f"calibrate --self: EM over {em['looks']} looks at {em['points']} points, {em['iterations']} iterations, "
              f"{em['points_departed']:.0f} points departed by their last look (posterior)"
              + (f" -> {args.out}" if args.out else "") + (f", stored in {args.map}/map.json" if args.write_map else ""))
        return 0
    print(f"calibrate [{model.detector}" + (f", max_distance {model.max_distance:g}" if model.detector == "guided" else "")
          + f"]: P_M overall {c.get('p_miss_overall', float('nan')):.3f} (table {model.p_miss}), "
          f"P_F {model.p_false:.4f} ({c.get('inlier_departed')}/{c.get('visible_departed')} departed points detected) "
          f"over {c.get('queries')} queries" + (f" -> {args.out}" if args.out else "") +
          (f", stored in {args.map}/map.json" if args.write_map else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "calibrate", argv)


if __name__ == "__main__":
    raise SystemExit(main())


