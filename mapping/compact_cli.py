"""``presist compact MAPDIR --out NEWMAP [--below S] [--at TIME] [--restore IDS]``: archive the points
whose survival at TIME is below S (:mod:`mapping.compact`), or bring archived ones back."""
from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from presist.mapping.compact import DEFAULT_BELOW

    parser.add_argument("map", metavar="MAPDIR", help="the map to compact")
    parser.add_argument("--out", required=True, metavar="NEWMAP", help="the compacted map (a new folder; MAPDIR stays)")
    parser.add_argument("--below", type=float, default=DEFAULT_BELOW, metavar="S",
                        help=f"retire the points whose survival at --at is below S ({DEFAULT_BELOW:g})")
    parser.add_argument("--at", type=float, default=None, metavar="TIME",
                        help="seconds on the dataset clock (default: the map's newest observation)")
    parser.add_argument("--restore", metavar="IDS",
                        help="instead: bring these archived point ids back (12,15,99 or @FILE, one per line)")
    parser.add_argument("--force", action="store_true", help="replace an existing NEWMAP")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.archive import ArchiveError
    from presist.mapping.compact import CompactError, parse_ids
    from presist.mapping.extend_cli import refuse_existing
    from presist.mapping.persistent_map import MapError, PersistentMap

    try:
        refuse_existing(args.out, args.force)
        restore = parse_ids(args.restore) if args.restore is not None else None
        pmap = PersistentMap.load(args.map)
        n0 = len(pmap.point_ids)
        new = pmap.compact(args.out, below=args.below, at=args.at, restore=restore)
    except (CompactError, ArchiveError, MapError, FileExistsError, OSError, ValueError) as e:
        print(f"presist compact: error: {e}", file=sys.stderr)
        return 2
    arch = 0 if new.archive is None else len(new.archive)
    if restore is not None:
        print(f"presist compact: restored {len(new.point_ids) - n0} point(s); {len(new.point_ids)} active, "
              f"{arch} archived -> {new.root}")
    else:
        c = new.meta["compactions"][-1]
        print(f"presist compact: {c['retired']} of {n0} points below survival {c['below']:g} at t={c['at']:g} s "
              f"archived; {c['kept']} active, {arch} in the archive -> {new.root}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "compact", argv)


if __name__ == "__main__":
    sys.exit(main())
