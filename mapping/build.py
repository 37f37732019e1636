"""``presist map DATASET --priors priors.jsonl --out MAPDIR``: the persistence-aware map.

map images → pycolmap SfM (resumable, in MAPDIR.work/) → segment association (median
prior per 3D point) → Weibull (k, λ) → FilterBank initialized with the map's own
detections → per-point descriptors → Sim3 to the ground-truth frame (when the map
images have poses) → MAPDIR written atomically.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from presist.mapping.association import (
    BACKGROUND_Q25,
    BACKGROUND_Q75,
    associate,
    mean_descriptors,
    observations_from_reconstruction,
)
from presist.mapping.dataset import Dataset, DatasetError, load
from presist.mapping.persistent_map import PersistentMap
# The prior and filter initialisation shared with attach and extend (re-exported from here).
from presist.mapping.point_priors import (  # noqa: F401
    P_MISS_UNSEEN,
    PriorConfig,
    first_observation_times,
    init_filter_bank,
    read_prior_map,
)
from presist.mapping.priors import duration_arg
from presist.mapping.sfm import MATCHERS, ODOMETRY_MAPPING, SfMConfig, SfMError, config_dict, run_sfm
from presist.mapping.sim3 import Sim3, Sim3Error, align_to_ground_truth, fit_sim3_to_poses, pose_errors  # noqa: F401

if TYPE_CHECKING:
    import pycolmap


class BuildError(ValueError):
    pass


@dataclass
class MapConfig(PriorConfig):
    _error: ClassVar[type[Exception]] = BuildError
    _what: ClassVar[str] = "map option"

    p_miss_unseen: float = P_MISS_UNSEEN  # multi-session maps: a later map image that should have seen a point and did not
    sfm: SfMConfig = field(default_factory=SfMConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_rates("p_miss_unseen")



def build_map(
    dataset: str | os.PathLike | Dataset,
    out: str | os.PathLike,
    priors: str | os.PathLike | None = None,
    config: MapConfig | Mapping[str, Any] | None = None,
    work: str | os.PathLike | None = None,
    verbose: bool = False,
    log: Callable[[str], None] = print,
    sessions: list[str] | None = None,
    ray: str | None = None,
) -> PersistentMap:
    """Build MAPDIR ``out`` from the dataset's map images (only those of ``sessions`` when given, e.g.
    one day's walk of a long store); returns the loaded map.

    ``ray``: a Ray cluster address for the feature extraction (``mapping.ray_extract``)."""
    cfg = MapConfig.from_any(config)
    t_total = time.perf_counter()
    ds = dataset if isinstance(dataset, Dataset) else load(dataset)
    out = Path(out)
    work = Path(work) if work is not None else out.parent / f"{out.name}.work"
    images = ds.by_role("map")
    if sessions:
        unknown = [s for s in sessions if s not in {im.session for im in images}]
        if unknown:
            have = sorted({im.session for im in images})
            raise BuildError(f"{ds.root / 'images.jsonl'}: no map images in session {unknown[0]!r} "
                             f"(map sessions: {', '.join(have[:8])}{', ...' if len(have) > 8 else ''})")
        images = [im for im in images if im.session in set(sessions)]
    if len(images) < 2:
        raise BuildError(f"{ds.root / 'images.jsonl'}: {len(images)} image(s) with role 'map'; need at least 2")
    names = [im.name for im in images]
    timings: dict[str, float] = {}

    prior_table: dict[tuple[str, int], tuple[float, float, float | None]] = {}
    prior_info: dict[str, Any] = {"path": None, "lines": 0, "sources": {}}
    has_masks = ds.has_masks("map")
    if priors is not None:
        prior_table, prior_info = read_prior_map(priors, ds)
    if not has_masks:
        log("no instance masks on the map images: every point gets the background prior")
    elif priors is None:
        log("no --priors given: every point gets the background prior")
    map_keys = [k for k in ds.mask_keys("map") if k[0] in set(names)]
    without = [k for k in map_keys if k not in prior_table] if priors is not None else []
    if without:
        log(f"{len(without)} of {len(map_keys)} map masks have no line in {priors} and do not vote "
            f"(first: {without[0][0]} mask {without[0][1]})")

    sfm = run_sfm(ds, images, work, cfg.sfm, verbose=verbose, log=log, ray=ray)
    timings.update(sfm.timings)
    rec = sfm.reconstruction

    t = time.perf_counter()
    obs = observations_from_reconstruction(rec, sfm.database, names)
    timings["observations_s"] = time.perf_counter() - t
    if obs.num_points == 0:
        raise BuildError("the reconstruction has no 3D points")

    t = time.perf_counter()
    masks = [ds.load_mask(n) if has_masks else None for n in names]
    timings["mask_io_s"] = time.perf_counter() - t

    t = time.perf_counter()
    assoc = associate(obs, masks, prior_table, (cfg.background_q25, cfg.background_q75))
    timings["S_T_s"] = time.perf_counter() - t

    t = time.perf_counter()
    from presist.persistence.weibull import weibull_from_quantiles

    k, lam = weibull_from_quantiles(assoc.q25, assoc.q75)
    obs_time = np.array([im.time for im in images], dtype=np.float64)[obs.image_idx]
    bank = init_filter_bank(np.asarray(k), np.asarray(lam), obs.point_idx, obs_time, cfg.p_miss, cfg.p_false)
    session_stats = None
    if len({im.session for im in images}) > 1:
        # Map images from several sessions: later sessions' misses count too (mapping/visibility.py).
        from presist.mapping.visibility import multi_session_bank

        bank, session_stats = multi_session_bank(
            np.asarray(k), np.asarray(lam), rec, obs.point_ids, obs.xyz, obs.point_idx, obs_time,
            {im.name: im.time for im in images}, {im.name: im.session for im in images},
            cfg.p_miss, cfg.p_false, cfg.p_miss_unseen)
    timings["filter_s"] = time.perf_counter() - t

    t = time.perf_counter()
    with __import__("pycolmap").Database.open(sfm.database) as db:
        image_ids = {im.name: int(im.image_id) for im in db.read_all_images()}
    desc = mean_descriptors(obs, sfm.database, image_ids)
    timings["descriptors_s"] = time.perf_counter() - t

    t = time.perf_counter()
    sim3, align = align_to_ground_truth(rec, ds)
    timings["sim3_s"] = time.perf_counter() - t

    from presist.mapping.features import resolve_conf

    n_reg = rec.num_reg_images()
    counts = {
        "map_images": len(images),
        "registered_images": int(n_reg),
        "registered_fraction": n_reg / len(images),
        "models": sfm.num_models,
        "pairs": sfm.num_pairs,
        "points": obs.num_points,
        "observations": int(len(obs.point_idx)),
        "map_masks": len(map_keys),
        "masks_without_prior": len(without),
        "mask_observations_without_prior": assoc.missing_prior_obs,
        **assoc.stats,
    }
    meta = {
        "dataset": {"path": str(ds.root.resolve()), "name": ds.name},
        # The sessions whose images the map holds (presist extend refuses to add one twice).
        "sessions": list(dict.fromkeys(im.session for im in images)),
        "priors": {**prior_info, "masks_without_prior": len(without),
                   "first_without_prior": list(without[0]) if without else None},
        "background_prior": {"q25": cfg.background_q25, "q75": cfg.background_q75},
        "filter": {"p_miss": cfg.p_miss, "p_false": cfg.p_false,
                   "init": "t0 = first map observation; one detection per distinct observation time"
                   + ("; misses where a later session's map image should have seen the point" if session_stats else ""),
                   "sessions": session_stats},
        "descriptors": {"kind": "mean of track SIFT descriptors, unit-L2, x512, uint8 (COLMAP database format)",
                        "dtype": "uint8"},
        "cameras": {k_: int(v) for k_, v in sfm.camera_ids.items()},
        # The mapping session's clock: queries are "days since map" after map_time.
        "map_time": float(max(im.time for im in images)),
        "map_time_start": float(min(im.time for im in images)),
        "poses": sfm.poses,
        "sfm_check": sfm.sfm_check,
        "notes": sfm.notes,
        "alignment": align,
        "matcher": sfm.matcher,
        "reused": sfm.reused,
        "counts": counts,
        "config": {**{k_: v for k_, v in asdict(cfg).items() if k_ != "sfm"}, "sfm": config_dict(cfg.sfm)},
        "sift": resolve_conf(cfg.sfm.sift),
        "work": str(work.resolve()),
        "timings": timings,
    }
    pmap = PersistentMap(
        root=out,
        reconstruction=rec,
        point_ids=obs.point_ids,
        xyz=obs.xyz,
        q25=assoc.q25,
        q75=assoc.q75,
        k=bank.k,
        lam=bank.lam,
        t0=bank.t0,
        votes=assoc.votes,
        bank=bank,
        descriptors=desc,
        sim3=sim3,
        meta=meta,
    )
    timings["total_s"] = time.perf_counter() - t_total  # up to writing MAPDIR
    pmap.save(out)
    return pmap


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", metavar="DATASET", help="presist dataset folder")
    parser.add_argument("--priors", metavar="PRIORS_JSONL", help="per-mask priors from `presist priors`")
    parser.add_argument("--out", required=True, metavar="MAPDIR", help="output map folder")
    parser.add_argument("--work", metavar="DIR", help="COLMAP work dir (default MAPDIR.work); a rerun resumes from it")
    parser.add_argument("--session", action="append", metavar="NAME",
                        help="map only the map images of this session (repeatable; default: every map image), "
                             "e.g. one day's walk of a long store")
    s = parser.add_argument_group("reconstruction")
    s.add_argument("--matcher", choices=MATCHERS, default="auto",
                   help="auto: exhaustive up to --exhaustive-max images, above it sequential (+ retrieval) "
                        "(odometry: spatial pairs from DATASET/odometry.jsonl when it covers every map image; "
                        "spatial with --poses known)")
    s.add_argument("--exhaustive-max", type=int, default=SfMConfig.exhaustive_max_images, metavar="N",
                   help=f"--matcher auto: exhaustive pairs up to N map images ({SfMConfig.exhaustive_max_images})")
    s.add_argument("--overlap", type=int, default=SfMConfig.sequential_overlap, metavar="N",
                   help="sequential matcher: neighbours in time order")
    s.add_argument("--retrieval", type=int, default=None, metavar="N",
                   help="sequential/retrieval matcher: bag-of-words neighbours per image (0: none; "
                        "default 8 when the map images span several sessions, else 0)")
    s.add_argument("--poses", choices=("auto", "sfm", "known"), default="auto",
                   help="sfm: estimate poses; known: keep the dataset's map poses fixed and only triangulate "
                        "points (scenes SfM cannot disambiguate, e.g. repeated shelves); auto (default): sfm, "
                        "falling back to known when every map image has a pose and SfM fails, registers "
                        "< 90%% or is off them after the Sim3 by > 2%% / 10%% of the extent (median / worst "
                        "camera centre) or > 1 / 5 deg (median / worst rotation); the decision is in map.json "
                        "sfm_check")
    s.add_argument("--odometry", choices=("auto", "off"), default="auto",
                   help="auto (default): when DATASET/odometry.jsonl has a pose for every map image, image pairs "
                        "come from those poses and the map is built from them (see --odometry-mapping)")
    s.add_argument("--odometry-mapping", choices=ODOMETRY_MAPPING, default=SfMConfig.odometry_mapping,
                   help="with odometry: seeded (default): cameras start at their odometry poses, then rounds of "
                        "triangulation and bundle adjustment with the odometry poses as priors (rotation "
                        "included); mapper+ba: COLMAP incremental mapping first, then the same rounds; mapper: "
                        "incremental mapping with position priors only")
    s.add_argument("--no-deterministic", dest="deterministic", action="store_false",
                   help="map with --num-threads threads (faster, but the model differs from run to run); "
                        "default: one mapping thread, the same model every time")
    s.add_argument("--refine-intrinsics", action="store_true",
                   help="also refine intrinsics given in cameras.json (unknown ones are always refined)")
    s.add_argument("--max-features", type=int, default=None, metavar="N", help="SIFT features per image")
    s.add_argument("--num-threads", type=int, default=-1, help="SIFT / matching threads (-1: all cores)")
    s.add_argument("--seed", type=int, default=0, help="RANSAC and mapper seed (0)")
    p = parser.add_argument_group("persistence")
    p.add_argument("--background-q25", type=duration_arg, default=BACKGROUND_Q25, metavar="DURATION",
                   help="prior of points on no mask (default 30 days)")
    p.add_argument("--background-q75", type=duration_arg, default=BACKGROUND_Q75, metavar="DURATION",
                   help="(default 1 year)")
    p.add_argument("--p-miss", type=float, default=MapConfig.p_miss,
                   help=f"persistence filter: missed-detection probability of a map observation ({MapConfig.p_miss:g})")
    p.add_argument("--p-false", type=float, default=MapConfig.p_false,
                   help=f"persistence filter: false-alarm probability ({MapConfig.p_false:g})")
    from presist.mapping.ray_cluster import add_ray_argument  # no ray import: only the option

    add_ray_argument(parser.add_argument_group("Ray"), "the feature extraction runs as Ray tasks (the same database)")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.ray_cluster import RayUnavailableError
    from presist.mapping.sfm import quiet_colmap

    verbose = bool(getattr(args, "verbose", False))
    quiet_colmap(verbose)
    sift = {} if args.max_features is None else {"max_num_features": args.max_features}
    try:
        cfg = MapConfig(
            background_q25=args.background_q25,
            background_q75=args.background_q75,
            p_miss=args.p_miss,
            p_false=args.p_false,
            sfm=SfMConfig(
                matcher=args.matcher,
                poses=args.poses,
                exhaustive_max_images=args.exhaustive_max,
                sequential_overlap=args.overlap,
                retrieval_num_images=args.retrieval,
                refine_intrinsics=args.refine_intrinsics,
                num_threads=args.num_threads,
                seed=args.seed,
                odometry=args.odometry,
                odometry_mapping=args.odometry_mapping,
                deterministic=args.deterministic,
                sift=sift,
            ),
        )
        pmap = build_map(args.dataset, args.out, args.priors, cfg, args.work, verbose=verbose,
                         sessions=getattr(args, "session", None), ray=getattr(args, "ray", None))
    except (DatasetError, BuildError, SfMError, ValueError, RayUnavailableError) as e:
        print(f"presist map: error: {e}", file=sys.stderr)
        return 2
    m = pmap.meta
    c, tm, al = m["counts"], m["timings"], m["alignment"]
    line = (
        f"presist map: {c['registered_images']}/{c['map_images']} map images registered, "
        f"{c['points']} points ({c['points_with_prior']} with a mask prior, {c['points_background']} background)"
    )
    if c["masks_without_prior"]:
        line += f", {c['masks_without_prior']} masks without prior"
    if m.get("poses") == "known":
        line += ", poses: the dataset's (fixed)"
    chk = m.get("sfm_check") or {}
    if chk.get("fallback_reason"):
        line += f" because SfM {chk['fallback_reason']}"
    elif al.get("aligned"):
        line += (f", centre error after Sim3 {al['center_error_median']:.3g} median / "
                 f"{al['center_error_max']:.3g} max ({100 * (al['center_error_median_rel'] or 0):.2f}% of extent), "
                 f"rotation {al['rotation_error_median_deg']:.2f} / {al['rotation_error_max_deg']:.2f} deg")
    line += (f"; SIFT {tm['sift_s']:.1f} s, matching {tm['matching_s']:.1f} s, mapping {tm['mapping_s']:.1f} s, "
             f"S_T time {1000 * tm['S_T_s']:.1f} ms → {pmap.root}")
    print(line)
    return 0
