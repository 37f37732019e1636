"""``presist extend MAPDIR DATASET --session NAME --out NEWMAP``: register a later session's map images
into a map (:mod:`mapping.extend`): new points with priors from the session's masks, the session's
detections and misses of the old points in their filters; MAPDIR is only read, NEWMAP written
atomically, a rerun after a kill resumes from the features cache (NEWMAP.work)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def refuse_existing(out: str, force: bool) -> None:
    """A NEWMAP that exists is replaced only with --force (shared by extend and compact)."""
    p = Path(out)
    if p.exists() and (not p.is_dir() or any(p.iterdir())) and not force:
        raise FileExistsError(f"--out {out}: exists; pass --force to replace it (or choose a new NEWMAP)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from presist.mapping.extend import ExtendConfig

    parser.add_argument("map", metavar="MAPDIR", help="the map to extend (from presist map, attach, extend or compact)")
    parser.add_argument("dataset", metavar="DATASET", help="dataset holding the session's images (role 'map')")
    parser.add_argument("--session", required=True, metavar="NAME", help="the session to register into the map")
    parser.add_argument("--out", required=True, metavar="NEWMAP", help="the extended map (a new folder; MAPDIR stays)")
    parser.add_argument("--priors", metavar="PRIORS_JSONL",
                        help="per-mask priors covering the session's masks (presist priors); without: the background prior")
    parser.add_argument("--work", metavar="DIR", help="features cache (default NEWMAP.work); a rerun resumes from it")
    parser.add_argument("--odometry", choices=("auto", "off"), default="auto",
                        help="auto: start the cameras at DATASET/odometry.jsonl's poses when it covers the session")
    parser.add_argument("--every", type=int, default=ExtendConfig.every, metavar="N",
                        help="keyframes: register every N-th map image of the session (default 1: all)")
    parser.add_argument("--min-inliers", type=int, default=ExtendConfig.min_inliers,
                        help=f"2D-3D inliers to register an image by its features ({ExtendConfig.min_inliers})")
    parser.add_argument("--min-track-length", type=int, default=ExtendConfig.min_track_length, metavar="N",
                        help=f"session images a new point needs ({ExtendConfig.min_track_length}; two-view points are "
                             "mostly wrong matches)")
    parser.add_argument("--evidence", choices=("calibrated", "fixed"), default=ExtendConfig.evidence,
                        help="the session's looks at old points: calibrated (the map's detection model, looks of the "
                             "session folded as correlated; default) or fixed (each look independent, --p-miss-unseen)")
    parser.add_argument("--p-miss-unseen", type=float, default=ExtendConfig.p_miss_unseen,
                        help="with --evidence fixed: P_M of a miss, an old point a session image should have seen and "
                             f"did not ({ExtendConfig.p_miss_unseen:g})")
    parser.add_argument("--readjust", action="store_true",
                        help="after the session, bundle-adjust the whole model (every image and point, old ones too) "
                             "with each image's odometry pose as a prior, every point id kept, and re-fit the map's "
                             "Sim3 (needs DATASET/odometry.jsonl for every map image; off by default: the old model "
                             "is never moved)")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed (0)")
    parser.add_argument("--force", action="store_true", help="replace an existing NEWMAP")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.dataset import DatasetError
    from presist.mapping.extend import ExtendConfig, ExtendError
    from presist.mapping.persistent_map import MapError, PersistentMap
    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(bool(getattr(args, "verbose", False)))
    try:
        refuse_existing(args.out, args.force)
        cfg = ExtendConfig(odometry=args.odometry, every=args.every, min_inliers=args.min_inliers, p_miss_unseen=args.p_miss_unseen,
                           min_track_length=args.min_track_length, evidence=args.evidence, seed=args.seed,
                           readjust=args.readjust)
        pmap = PersistentMap.load(args.map)
        new = pmap.extend(args.dataset, args.session, args.out, priors=args.priors, config=cfg, work=args.work,
                          log=lambda s: None)
    except (DatasetError, ExtendError, MapError, FileExistsError, ValueError) as e:
        print(f"presist extend: error: {e}", file=sys.stderr)
        return 2
    x = new.meta["extensions"][-1]
    how = f"{x['registered_by_features']}/{x['images']} images registered by features"
    if x["registered_by_odometry"]:
        how += f", {x['registered_by_odometry']} at their odometry pose"
    if x["not_registered"]:
        how += f", {x['not_registered']} not registered"
    print(f"presist extend: {x['session']}: {how}; {x['old_points_detected']} old points seen, {x['misses']} misses, "
          f"{x['new_points']} new points ({len(new.point_ids)} in all); {x['timings']['total_s']:.1f} s -> {new.root}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "extend", argv)


if __name__ == "__main__":
    sys.exit(main())
