"""``presist localize``: the query path (``reloc.localize``) as a stage, into results.jsonl.

``presist localize MAPDIR DATASET --out results.jsonl`` localizes the dataset's query images
(``reloc.results.localize_to_file``: resumed, written atomically); ``--update --evidence LOG``
folds each query's evidence into the filters before the next (``reloc.evidence``);
``--correspondences FILE`` / ``--hloc ...`` take another matcher's 2D-3D matches
(``reloc.correspondences``); ``--viz N`` draws the N worst and best queries (``reloc.viz``).
"""
from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from presist.mapping.ray_cluster import RayUnavailableError

from .localize import LocalizeConfig, LocalizeError
from .matching import MatchConfig
from .pruning import PruneConfig
from .ransac import ESTIMATORS, REFINERS, RansacConfig
from .results import localize_correspondences_to_file, localize_to_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", metavar="MAPDIR", help="map directory from presist map")
    parser.add_argument("dataset", metavar="DATASET", help="dataset whose role 'query' images are localized")
    parser.add_argument("--out", required=True, help="results.jsonl (resumed when it exists)")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--threshold", type=float, default=0.25, help="drop matched points with survival below this (0.25)")
    g.add_argument("--no-prune", action="store_true", help="no survival pruning (the unfiltered baseline)")
    pg = parser.add_mutually_exclusive_group()
    pg.add_argument("--prune-before-matching", action="store_true",
                    help="drop low-survival map points before matching (ratio test among survivors; the default "
                         "for exact matchers)")
    pg.add_argument("--prune-after-matching", action="store_true",
                    help="match against every point, then drop the matches on low-survival points (the default "
                         "with --matcher hnsw)")
    parser.add_argument("--name", help="method label in results/report (default: 'none' or 'prune@THR')")
    parser.add_argument("--estimator", choices=ESTIMATORS, default="ours",
                        help="ours: EPnP RANSAC with iteration count; pycolmap: COLMAP LO-RANSAC; opencv: solvePnPRansac")
    parser.add_argument("--refine", choices=REFINERS, default="lm", help="refinement of our RANSAC's pose (lm)")
    parser.add_argument("--seed", type=int, default=0, help="seed of RANSAC's samples (0; a run is repeatable)")
    parser.add_argument("--images", nargs="+", help="only these query images (names as in images.jsonl)")
    parser.add_argument("--ratio", type=float, default=0.8, help="Lowe ratio for 2D-3D matching (0.8)")
    parser.add_argument("--matcher", choices=("hnsw", "brute", "flann", "auto"), default="hnsw",
                        help="hnsw: approximate (faiss HNSW graph, reproducible; the default); brute: exact; "
                             "flann: OpenCV kd-trees; auto: brute up to 50000 points, else flann")
    parser.add_argument("--hnsw-ef", type=int, default=MatchConfig.hnsw_ef_search,
                        help=f"hnsw: candidates kept while searching ({MatchConfig.hnsw_ef_search}); more: closer to exact, slower")
    parser.add_argument("--hnsw-threads", type=int, default=MatchConfig.hnsw_threads,
                        help="hnsw: OpenMP threads of one search (0, the default: faiss's own, every core); 1 where "
                             "the cores are busy with other work (a two-thread search waits on its slower thread)")
    parser.add_argument("--backend", choices=("auto", "numpy", "torch"), default="auto",
                        help="auto (default): on a machine where torch sees a CUDA GPU, every search is exact on "
                             "it (torch); elsewhere numpy and --matcher. numpy / torch: exact search (--matcher "
                             "brute; retrieval candidate sets) on numpy (BLAS) or torch (CPU threads, CUDA when present)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="torch device (auto)")
    parser.add_argument("--retrieval", choices=("none", "bow"), default="none",
                        help="bow: match only against the points of the --retrieval-k most similar map images "
                             "(tf-idf bag of words), full map when fewer than --retrieval-min-matches survive")
    parser.add_argument("--retrieval-k", type=int, default=10, help="map images retrieved per query (10)")
    parser.add_argument("--retrieval-min-matches", type=int, default=30,
                        help="fewer correspondences than this from the retrieved images: full-map fallback (30)")
    parser.add_argument("--workers", type=int, default=1,
                        help="localize queries in N processes (results identical to serial; default 1)")
    parser.add_argument("--max-error", type=float, default=8.0, help="inlier reprojection threshold in pixels (8)")
    parser.add_argument("--min-inliers", type=int, default=12, help="inliers needed to call a query localized (12)")
    parser.add_argument("--confidence", type=float, default=0.99, help="RANSAC confidence p (0.99)")
    parser.add_argument("--min-iterations", type=int, default=RansacConfig.min_iterations,
                        help=f"RANSAC iteration floor ({RansacConfig.min_iterations})")
    parser.add_argument("--max-iterations", type=int, default=RansacConfig.max_iterations,
                        help=f"RANSAC iteration cap ({RansacConfig.max_iterations})")
    parser.add_argument("--sample-size", type=int, default=RansacConfig.sample_size,
                        help=f"EPnP minimal sample size ({RansacConfig.sample_size})")
    parser.add_argument("--feature-cache", metavar="DIR", help="cache query SIFT here (reused across runs)")
    parser.add_argument("--departed", action="store_true",
                        help="synthetic stores (tracks.jsonl): add to each line the share of its correspondences "
                             "(matched, kept, RANSAC inliers) on objects gone by the query time (ground truth)")
    add_correspondence_arguments(parser)  # --correspondences FILE, --hloc FEATURES MATCHES PAIRS
    parser.add_argument("--viz", type=int, default=0, metavar="N",
                        help="draw the correspondences (pruned / outlier / inlier) of the N worst and N best "
                             "queries into <out>.viz/ (default 0: none)")
    from .evidence.updater import add_localize_arguments

    add_localize_arguments(parser)
    from . import sampler_cli

    sampler_cli.add_arguments(parser)  # --sampler prosac, --quality survival|exmaps, --t-half, robustness
    add_ray_arguments(parser)


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    from presist.mapping.ray_cluster import add_ray_argument  # no ray import: only the option

    g = parser.add_argument_group("Ray (queries sharded over a cluster's workers)")
    add_ray_argument(g, "the map goes once into the object store; the same lines as without it")
    g.add_argument("--ray-workers", type=int, metavar="N",
                   help="localizer actors (default: the cluster's CPUs; each loads the map once)")
    g.add_argument("--ray-shard", type=int, metavar="N", help="queries per task (default: about 4 tasks per actor)")
    g.add_argument("--ray-window", type=float, metavar="S",
                   help="with --update: queries of a window of S seconds (default 3600) localize against the map as "
                        "of the window's start, their evidence merged into the log in time order (reloc.ray_update)")


def add_correspondence_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("another matcher's correspondences (instead of SIFT matching)")
    g.add_argument("--correspondences", metavar="FILE",
                   help="per query: image, time, points2D, point3D_ids (JSONL or npz; see reloc/correspondences.py)")
    g.add_argument("--hloc", nargs=3, metavar=("FEATURES_H5", "MATCHES_H5", "PAIRS"),
                   help="hloc's features.h5, matches.h5 and query-map pairs file")


def config_from_args(args: argparse.Namespace) -> LocalizeConfig:
    from . import sampler_cli

    return sampler_cli.apply(args, _base_config(args))


def _base_config(args: argparse.Namespace) -> LocalizeConfig:
    return LocalizeConfig(
        name=args.name,
        estimator=args.estimator,
        seed=args.seed,
        departed=bool(getattr(args, "departed", False)),
        prune=PruneConfig(enabled=not args.no_prune, threshold=args.threshold,
                          before_matching=(True if args.prune_before_matching else
                                           False if args.prune_after_matching else None)),
        match=MatchConfig(ratio=args.ratio, method=args.matcher, hnsw_ef_search=args.hnsw_ef,
                          hnsw_threads=args.hnsw_threads, backend=args.backend,
                          device=args.device,
                          retrieval={"method": args.retrieval, "k": args.retrieval_k,
                                     "min_matches": args.retrieval_min_matches}),
        ransac=RansacConfig(
            sample_size=args.sample_size,
            max_error_px=args.max_error,
            confidence=args.confidence,
            min_iterations=args.min_iterations,
            max_iterations=args.max_iterations,
            refine=args.refine,
            min_inliers=args.min_inliers,
            seed=args.seed,
        ),
    )


def run(args: argparse.Namespace) -> int:
    from presist.mapping.dataset import DatasetError

    try:
        conf = config_from_args(args)
        if args.workers < 1:
            raise LocalizeError(f"--workers: must be >= 1, got {args.workers}")
        from . import sampler_cli
        from .evidence.updater import updater_from_args

        # --quality exmaps --update: ExMaps' live model; otherwise --update is the filters' evidence loop.
        evidence = sampler_cli.updater(args, conf) or updater_from_args(args, conf)
        if evidence is not None and (args.correspondences is not None or args.hloc is not None):
            raise LocalizeError("--update folds evidence from presist's own matching; it cannot be combined "
                                "with --correspondences / --hloc")
        # Evidence updates change the map after each query: those runs stay serial, in time order.
        workers = 1 if evidence is not None else args.workers
        got = run_correspondences(args, conf) if not getattr(args, "ray", None) else None
        if getattr(args, "ray", None):
            rows = run_ray(args, conf, evidence)
        elif got is not None:  # --correspondences / --hloc: another matcher's matches
            rows, conf = got
        else:
            rows = localize_to_file(args.map, args.dataset, args.out, conf, args.images,
                                    feature_cache=args.feature_cache, verbose=bool(getattr(args, "verbose", False)),
                                    evidence=evidence, workers=workers)
            if getattr(args, "viz", 0):
                from .viz import draw_extremes

                draw_extremes(args.map, args.dataset, args.out, conf, rows, args.viz,
                              feature_cache=args.feature_cache)
    except (DatasetError, LocalizeError, ValueError, RayUnavailableError) as e:
        if getattr(args, "verbose", False):
            raise
        print(f"presist localize: {e}", file=sys.stderr)
        return 2
    n = len(rows)
    ok = sum(r["success"] for r in rows)
    ratios = [r["inlier_ratio"] for r in rows if r["inlier_ratio"] is not None]
    iters = [r["iterations"] for r in rows if r["iterations"] is not None]
    terr = [r["t_err"] for r in rows if r["t_err"] is not None]
    ratio = f"{np.mean(ratios) * 100:.1f} %" if ratios else "—"
    its = f"{np.mean(iters):.0f}" if iters else "—"
    err = f"{np.median(terr):.3f}" if terr else "—"
    dep = ""
    kept = [r["departed"]["kept"] for r in rows if (r.get("departed") or {}).get("kept") is not None]
    inl = [r["departed"]["inliers"] for r in rows if (r.get("departed") or {}).get("inliers") is not None]
    if kept:
        dep = (f", on departed objects (ground truth) {np.mean(kept) * 100:.1f} % of the correspondences"
               + (f" and {np.mean(inl) * 100:.1f} % of the inliers" if inl else ""))
    print(f"localize [{conf.method}]: {ok}/{n} localized, inlier ratio {ratio}, iterations {its}, "
          f"median t err {err}{dep}{_latency_text(rows)} -> {args.out}")
    return 0


def _latency_text(rows: list[dict[str, Any]]) -> str:
    """``, query median / p99 (first): ... ms, map load ... s`` from the run's lines (reloc.summary)."""
    from .summary import latency_stats

    if not rows or not any(r.get("run_query") is not None for r in rows):
        return ""
    lat = latency_stats(rows)
    q = lat["query_s"] or {}
    parts = []
    if q:
        parts.append(f"query median {1e3 * q['median']:.1f} ms / p99 {1e3 * q['p99']:.1f} ms")
    if lat["first_query_s"] is not None:
        parts.append(f"first query {1e3 * lat['first_query_s']:.1f} ms")
    if lat["map_load_s"] is not None:
        parts.append(f"map load {lat['map_load_s']:.2f} s")
    return (", " + ", ".join(parts)) if parts else ""


def run_ray(args: argparse.Namespace, conf: LocalizeConfig, evidence: Any) -> list[dict[str, Any]]:
    """``--ray ADDRESS``: ``reloc.ray_localize`` (``reloc.ray_update`` with ``--update``)."""
    if args.correspondences is not None or args.hloc is not None:
        raise LocalizeError("--ray shards presist's own matching; given correspondences (--correspondences / --hloc) "
                            "run without it")
    if getattr(args, "viz", 0):
        raise LocalizeError("--viz draws from this process: run it without --ray (the results file is the same)")
    if evidence is not None:
        from .ray_update import localize_update_ray

        return localize_update_ray(args, conf)
    if getattr(args, "ray_window", None) is not None:
        raise LocalizeError("--ray-window applies to --update runs")
    from .ray_localize import localize_to_file_ray

    return localize_to_file_ray(args.map, args.dataset, args.out, args.ray, conf, args.images,
                                workers=args.ray_workers, shard_size=args.ray_shard,
                                feature_cache=args.feature_cache, log=print)


def run_correspondences(args: argparse.Namespace,
                        conf: LocalizeConfig) -> tuple[list[dict[str, Any]], LocalizeConfig] | None:
    """(rows, config) for ``presist localize`` when correspondences were given, else None (the SIFT path)."""
    from .correspondences import CorrespondenceError, correspondence_method

    if getattr(args, "correspondences", None) is None and getattr(args, "hloc", None) is None:
        return None
    if getattr(args, "prune_before_matching", False):
        raise CorrespondenceError("--prune-before-matching does not apply to given correspondences "
                                  "(they are pruned as they come, after matching)")
    conf = correspondence_method(conf)
    rows = localize_correspondences_to_file(args.map, args.dataset, args.out, args.correspondences,
                                            tuple(args.hloc) if args.hloc else None, conf, args.images)
    return rows, conf


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "localize", argv)


if __name__ == "__main__":
    raise SystemExit(main())
