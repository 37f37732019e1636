"""``presist dataset``: presist datasets made from other tools' files.

``presist dataset from-hloc QUERIES_WITH_INTRINSICS --times TIMES [--images DIR] --out DATASET``
turns hloc's query list (``name MODEL WIDTH HEIGHT PARAMS...`` per line, COLMAP's camera
convention) and the queries' times into a dataset of role ``query`` images, the DATASET that
``presist localize MAPDIR DATASET --hloc FEATURES_H5 MATCHES_H5 PAIRS`` takes:

* cameras: one per distinct intrinsics line, with the principal point moved to cameras.json's
  OpenCV convention (COLMAP puts pixel centres at +0.5; copying hloc's numbers unchanged would
  shift every pose by a fraction of a degree);
* times: the times file (CSV ``name,time`` or JSONL; seconds or ISO 8601, as ``presist attach
  --times``), else, with ``--images``, EXIF DateTimeOriginal; a query with neither is an error;
* images: with ``--images DIR``, symlinks to ``DIR/<name>`` (sizes checked against the
  intrinsics), so plain ``presist localize`` can run SIFT on them too; without, the dataset
  records that it has no image files (``"image_files": false``): given correspondences
  (``--hloc``, ``--correspondences``) never read the images.

DATASET is built beside ``--out`` and moved into place, so a failed run leaves no half dataset;
a rerun replaces a dataset this command made.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from presist.mapping.dataset import (
    CAMERA_MODELS,
    Camera,
    Dataset,
    DatasetError,
    ImageRecord,
    colmap_to_opencv_params,
    load,
    write_dataset,
)

MADE_BY = "presist dataset from-hloc"


class DatasetCliError(ValueError):
    pass


def _replaceable(out: Path) -> bool:
    """An absent or empty folder, or a dataset this command made (a rerun rebuilds it)."""
    if not out.exists():
        return True
    if not out.is_dir():
        return False
    if not any(out.iterdir()):
        return True
    try:
        return json.loads((out / "dataset.json").read_text()).get("made_by") == MADE_BY
    except (OSError, ValueError, AttributeError):
        return False


def dataset_from_hloc(
    queries: str | os.PathLike,
    out: str | os.PathLike,
    times: str | os.PathLike | Mapping[str, Any] | None = None,
    images: str | os.PathLike | None = None,
    session: str = "query",
    name: str | None = None,
) -> Dataset:
    """A presist dataset of hloc's queries (role ``query``) in ``out``; see the module docstring."""
    from presist.mapping.hloc_io import read_queries_with_intrinsics
    from presist.mapping.times import exif_time, parse_time, read_times

    out = Path(out)
    qs = read_queries_with_intrinsics(queries)
    if times is None and images is None:
        raise DatasetCliError("give --times TIMES (CSV name,time or JSONL; seconds or ISO 8601), or --images DIR "
                              "whose files carry EXIF DateTimeOriginal")
    given = ({str(k): parse_time(v, f"times[{k!r}]") for k, v in times.items()} if isinstance(times, Mapping)
             else read_times(times) if times is not None else {})
    img_dir = Path(images).resolve() if images is not None else None
    if img_dir is not None:
        if not img_dir.is_dir():
            raise DatasetCliError(f"--images {img_dir}: no such folder")
        absent = [q.name for q in qs if not (img_dir / q.name).is_file()]
        if absent:
            raise DatasetCliError(f"--images {img_dir}: {len(absent)} of the {len(qs)} queries are not there, e.g. "
                                  f"{absent[:5]} (names are paths relative to it, as in {queries}); without "
                                  "--images the dataset serves --hloc / --correspondences")
    t_of: dict[str, float] = {}
    missing, n_exif = [], 0
    for q in qs:
        t = given.get(q.name)
        if t is None and img_dir is not None:
            t = exif_time(img_dir / q.name)
            n_exif += t is not None
        if t is None:
            missing.append(q.name)
        else:
            t_of[q.name] = t
    if missing:
        src = f"not in {times}" if times is not None and not isinstance(times, Mapping) else "no time given"
        raise DatasetCliError(f"{len(missing)} of the {len(qs)} queries have no time ({src}"
                              f"{', no EXIF DateTimeOriginal' if img_dir is not None else ''}), e.g. {missing[:5]}; "
                              "give them in --times (name,time: seconds or ISO 8601, on the map's clock)")

    cams: dict[tuple[Any, ...], Camera] = {}
    recs = []
    for q in qs:
        if q.model not in CAMERA_MODELS:
            raise DatasetCliError(f"{queries}: query {q.name}: camera model {q.model} is not one presist datasets "
                                  f"take ({', '.join(CAMERA_MODELS)})")
        key = (q.model, q.width, q.height, tuple(q.params))
        if key not in cams:
            # hloc's params are COLMAP's (pixel centres at +0.5); cameras.json's are OpenCV's.
            cams[key] = Camera(str(len(cams) + 1), q.model, q.width, q.height, colmap_to_opencv_params(q.model, q.params))
        recs.append(ImageRecord(q.name, session, t_of[q.name], cams[key].id, "query", None))

    if not _replaceable(out):
        raise DatasetCliError(f"--out {out}: exists and is not a dataset `{MADE_BY}` made; remove it or choose "
                              "another folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        if img_dir is not None:
            for q in qs:
                link = tmp / "images" / q.name
                link.parent.mkdir(parents=True, exist_ok=True)
                os.symlink(img_dir / q.name, link)
        write_dataset(tmp, name or f"from-hloc:{Path(queries).name}", list(cams.values()), recs, extra_meta={
            "made_by": MADE_BY,
            "image_files": img_dir is not None,
            "inputs": {"queries": str(Path(queries).resolve()),
                       "times": None if times is None or isinstance(times, Mapping) else str(Path(times).resolve()),
                       "images": None if img_dir is None else str(img_dir),
                       "times_from_exif": n_exif,
                       "camera_convention": "hloc/COLMAP params, principal point -0.5 to OpenCV's"}})
        try:
            load(tmp)
        except DatasetError as e:
            raise DatasetCliError(f"the inputs do not form a valid dataset: {e}") from None
        old = None
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load(out)


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="what", metavar="FROM", required=True)
    h = sub.add_parser("from-hloc", help="a query dataset from hloc's queries_with_intrinsics.txt and times",
                       description="A dataset of role 'query' images from hloc's query list (COLMAP camera "
                                   "params, principal point converted to OpenCV's) and the queries' times: "
                                   "the DATASET of `presist localize MAPDIR DATASET --hloc ...`.")
    h.add_argument("queries", metavar="QUERIES_WITH_INTRINSICS",
                   help="hloc's 'name MODEL WIDTH HEIGHT PARAMS...' list (or a glob pattern of such files)")
    h.add_argument("--times", metavar="TIMES",
                   help="CSV (name,time) or JSONL ({name, time}); seconds or ISO 8601 (no zone: UTC), on the "
                        "map's clock. Required unless --images files carry EXIF DateTimeOriginal")
    h.add_argument("--images", metavar="DIR",
                   help="folder of the query images by their hloc names (optional: --hloc and --correspondences "
                        "never read them; plain SIFT localize does)")
    h.add_argument("--out", required=True, metavar="DATASET", help="output dataset folder")
    h.add_argument("--session", default="query", help="session name of the queries (query)")
    h.add_argument("--name", help="dataset name (default from-hloc:<queries file name>)")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.hloc_io import HlocFormatError

    try:
        ds = dataset_from_hloc(args.queries, args.out, times=args.times, images=args.images, session=args.session,
                               name=args.name)
    except (DatasetCliError, DatasetError, HlocFormatError, ValueError) as e:
        print(f"presist dataset from-hloc: error: {e}", file=sys.stderr)
        return 2
    imgs = "symlinked" if ds.meta.get("image_files") else "none (for --hloc / --correspondences)"
    print(f"presist dataset from-hloc: {len(ds.images)} queries, {len(ds.cameras)} camera(s) (principal point "
          f"-0.5: OpenCV's convention), images: {imgs} -> {ds.root}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "dataset", argv)


if __name__ == "__main__":
    sys.exit(main())
