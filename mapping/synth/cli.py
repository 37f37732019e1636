"""``presist synth OUT``: the synthetic store as a dataset (``generate``), or its events only
(``--tracks-only``, :mod:`~mapping.synth.tracks_only`)."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .generate import PRESETS, generate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out", type=Path, metavar="OUT", help="output dataset folder (must be empty or new, unless --force)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="default", help="store size and image counts (default: default)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same dataset bytes")
    parser.add_argument("--force", action="store_true", help="replace a non-empty OUT")
    parser.add_argument("--tracks-only", action="store_true",
                        help="events only, no images: OUT/tracks.jsonl + tracks.json over --days (seconds)")
    parser.add_argument("--days", type=float, default=None,
                        help="days of the store: --preset long: daily walks and query sessions on days 0..N-1 "
                             "(default 30); other presets: query sessions at 09:00 and 17:00 of days 1..N (default: "
                             "the preset's own); with --tracks-only: days to simulate (default 40)")


def run(args: argparse.Namespace) -> int:
    if args.tracks_only:
        from .tracks_only import write_tracks_only

        try:
            t0 = time.perf_counter()
            days = 40.0 if args.days is None else args.days
            meta = write_tracks_only(args.out, days, args.seed, args.preset, force=args.force)
        except (FileExistsError, ValueError) as e:
            print(f"presist synth: {e}", file=sys.stderr)
            return 2
        print(f"synth: {args.out}: {meta['n_tracks']} tracks over {days:g} days, "
              f"{len(meta['look_times_s'])} looks, no images; {time.perf_counter() - t0:.1f} s")
        return 0
    days = None
    if args.days is not None:
        if args.days != int(args.days):
            print(f"presist synth: --days: a rendered store needs a whole number of days, got {args.days:g}", file=sys.stderr)
            return 2
        days = int(args.days)
    try:
        out = generate(args.out, args.preset, args.seed, force=args.force, progress=True, days=days)
    except (FileExistsError, ValueError) as e:
        print(f"presist synth: {e}", file=sys.stderr)
        return 2
    st = generate.last_stats  # type: ignore[attr-defined]
    ctx = " ".join(f"{k}={v}" for k, v in st["by_context"].items())
    print(
        f"synth: {out}: {st['images']} images ({st['map_images']} map) in {st['sessions']} sessions, "
        f"{st['objects']} objects; tracks by context: {ctx}; {st['seconds']:.1f} s"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "synth", argv)


if __name__ == "__main__":
    sys.exit(main())
