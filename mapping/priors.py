"""``presist priors SOURCE DATASET --out priors.jsonl``: one survival prior per instance mask.

Sources here: ``table`` (class-only baseline from a JSON table), ``constant`` (one
q25/q75 for all), ``oracle`` (each object's true remaining life at its image's time,
synthetic data) and ``oracle-context`` (its context's true lifetime quantiles, counted
from placement). The
learned sources (``lang``, ``lang-single``, ``lang-per-horizon``, ``vis``) live in
modules imported only when used; a build without them says so.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections import Counter
from pathlib import Path

from presist.mapping.dataset import Dataset, DatasetError, load

# source -> module providing add_arguments(parser, source) and run(args) -> int
LAZY_SOURCES: dict[str, str] = {
    "lang": "presist.mapping.priors_lang",
    "lang-single": "presist.mapping.priors_lang",
    "lang-per-horizon": "presist.mapping.priors_lang",
    "vis": "presist.mapping.priors_vis",
}
BUILTIN = ("table", "constant", "oracle", "oracle-context")
ROLES = ("map", "query", "all")


def duration_arg(text: str) -> float:
    """argparse type for durations: seconds or with a unit ('10 min', '2 days'); positive."""
    from presist.persistence.lang.durations import DurationError, parse_duration

    try:
        v = parse_duration(text)
    except DurationError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive duration, got {text!r}")
    return v


def _lazy_module(source: str):
    """(module, None), or (None, why) when this build cannot provide the source.

    A missing module says "not installed"; a module that fails to import (e.g. a
    missing optional dependency) must not break the other sources, so it is reported
    only when that source is used.
    """
    name = LAZY_SOURCES[source]
    try:
        return importlib.import_module(name), None
    except ModuleNotFoundError as e:
        if e.name is not None and (name == e.name or name.startswith(e.name + ".")):
            return None, f"source {source!r} is not installed in this build"
        return None, f"source {source!r} is unavailable: {e}"
    except ImportError as e:
        return None, f"source {source!r} is unavailable: {e}"


def _common(p: argparse.ArgumentParser, role: bool = True) -> None:
    p.add_argument("dataset", metavar="DATASET", help="presist dataset folder")
    p.add_argument("--out", required=True, metavar="PRIORS_JSONL", help="where to write priors.jsonl")
    if role:
        p.add_argument("--role", choices=ROLES, default="map",
                       help="masks of which images (default: map; all = map and query)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)

    def builtin(name: str, help: str) -> argparse.ArgumentParser:  # its --help says what it is, as the list does
        return sub.add_parser(name, help=help, description=help)

    t = builtin("table", "per-label quantiles from a class table (class-only baseline)")
    _common(t)
    t.add_argument("--table", metavar="PATH",
                   help="class table JSON (default: the one shipped in persistence/data/class_table.json)")
    c = builtin("constant", "the same q25/q75 for every mask")
    _common(c)
    c.add_argument("--q25", type=duration_arg, required=True, metavar="DURATION",
                   help="seconds, or with a unit: 600, '10 min', '2 days'")
    c.add_argument("--q75", type=duration_arg, required=True, metavar="DURATION", help="as --q25; longer than it")
    o = builtin("oracle", "each object's true remaining-life quantiles at its image's time "
                "(from tracks.jsonl placed + weibull_k/weibull_lambda; upper bound, synthetic data)")
    _common(o)
    oc = builtin("oracle-context", "the dataset's true_q25/true_q75 per track: its context's lifetime "
                  "counted from placement, not from the sighting")
    _common(oc)
    for source, module in LAZY_SOURCES.items():
        # A placeholder that takes the rest of the command line as is: the source's module (and
        # its heavy dependencies: an HTTP client, torch) is imported in run() only when this
        # source is the one used, which then parses the rest with the module's own options.
        p = sub.add_parser(source, help=f"see `presist priors {source} --help` ({module}, imported when used)",
                           add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs=argparse.REMAINDER, help=f"the options of `presist priors {source}`")
        p.set_defaults(source=source)


def _lazy_args(mod, source: str, rest: list[str]) -> argparse.Namespace:
    """The lazy source's own parser (common options + the module's) applied to ``rest``."""
    # A module may describe each of its sources (priors_lang serves three) in add_arguments.
    doc = None if hasattr(mod, "SOURCE_HELP") else ((mod.__doc__ or "").strip().splitlines() or [None])[0]
    p = argparse.ArgumentParser(prog=f"presist priors {source}", description=doc)
    _common(p, role=False)  # the module adds its own image selection
    mod.add_arguments(p, source)
    return p.parse_args(rest)


def _masks(ds: Dataset, role: str):
    from presist.persistence.prior_sources import MaskInfo

    keys = ds.mask_keys(None if role == "all" else role)
    out = []
    for name, mid in keys:
        inst = ds.instances(name)[mid]
        out.append(MaskInfo(name, mid, inst.label, inst.track))
    return out


def track_lives(ds: Dataset):
    """track id -> TrackLife from tracks.jsonl's optional placed / weibull_k / weibull_lambda.

    A track without ``placed`` or without the ``weibull_k`` key is left out (the oracle then
    names it); ``weibull_k: null`` means it never leaves and keeps its true_q25/true_q75.
    ``min_life_s`` (a forced lifetime's conditioning bound) and ``parent_life: "min"`` (the life
    ends when the parent track's does, if earlier) make the remaining life exact for those tracks;
    ``parent_life: "shared"`` (carried items: one life with the carrier, same law) needs nothing.
    """
    from dataclasses import replace

    from presist.persistence.prior_sources import OracleError, TrackLife

    out = {}
    for tid, t in ds.tracks.items():
        placed = t.extra.get("placed")
        if not isinstance(placed, (int, float)) or "weibull_k" not in t.extra:
            continue
        k, lam = t.extra.get("weibull_k"), t.extra.get("weibull_lambda")
        static = (t.true_q25, t.true_q75) if t.true_q25 is not None and t.true_q75 is not None else None
        lo = t.extra.get("min_life_s")
        lo = float(lo) if isinstance(lo, (int, float)) else None
        if k is None or lam is None:
            out[tid] = TrackLife(float(placed), None, None, static)
        else:
            out[tid] = TrackLife(float(placed), float(k), float(lam), static, min_life=lo)
    for tid, t in ds.tracks.items():
        parent = t.extra.get("parent")
        if tid in out and t.extra.get("parent_life") == "min":
            if parent not in out:
                raise OracleError(f"tracks.jsonl: track {tid!r} ends with its parent {parent!r}, which has no "
                                 "placed / weibull_k; regenerate the store with `presist synth`")
            out[tid] = replace(out[tid], parent=out[parent])
    return out


def run(args: argparse.Namespace) -> int:
    source = args.source
    prog = f"presist priors {source}"
    if source in LAZY_SOURCES:
        mod, why = _lazy_module(source)
        if mod is None:
            print(f"{prog}: error: {why}", file=sys.stderr)
            return 2
        sargs = _lazy_args(mod, source, args.rest)
        sargs.source, sargs.verbose = source, getattr(args, "verbose", False)
        return int(mod.run(sargs) or 0)

    from presist.persistence.prior_sources import (
        ClassTableError,
        OracleError,
        constant_priors,
        load_class_table,
        oracle_priors,
        residual_oracle_priors,
        table_priors,
    )
    from presist.persistence.priors_file import write_priors

    t_start = time.perf_counter()
    try:
        ds = load(args.dataset)
        masks = _masks(ds, args.role)
        if not masks:
            print(f"{prog}: error: no instance masks in the {args.role} images of {ds.root} "
                  "(masks/<image>.png + masks/<image>.json)", file=sys.stderr)
            return 2
        detail = ""
        if source == "table":
            table = load_class_table(args.table)
            records = table_priors(masks, table)
            fallback = Counter(r.extra.get("label") for r in records if r.extra.get("fallback"))
            detail = f"table {table.path}: {len(records) - sum(fallback.values())} matched a label"
            if fallback:
                top = ", ".join(f"{k!r}" for k, _ in fallback.most_common(5))
                detail += f", {sum(fallback.values())} took the default (labels not in the table: {top})"
        elif source == "constant":
            records = constant_priors(masks, args.q25, args.q75)
            detail = f"q25={args.q25:g} s, q75={args.q75:g} s"
        elif source == "oracle":
            times = {im.name: im.time for im in ds.images}
            records = residual_oracle_priors(masks, track_lives(ds), times)
            detail = f"{len({r.extra['track'] for r in records})} tracks, remaining life at each image's time"
        elif source == "oracle-context":
            truth = {tid: (t.true_q25, t.true_q75) for tid, t in ds.tracks.items()}
            records = oracle_priors(masks, truth, source="oracle-context")
            detail = f"{len({r.extra['track'] for r in records})} tracks, per-context quantiles from placement"
        else:  # argparse only lets known sources through
            raise AssertionError(source)
    except (DatasetError, ClassTableError, OracleError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_priors(out, records)
    dt = time.perf_counter() - t_start
    print(f"{prog}: {len(records)} masks of {len({m.image for m in masks})} {args.role} images → {out} "
          f"({detail}; predictor time {dt:.2f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "priors", argv)


if __name__ == "__main__":
    sys.exit(main())
