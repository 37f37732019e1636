"""hloc's outputs for the tiny store's map, written in hloc's layouts (h5py), shared by the hloc
tests and the docs examples: what a user of hloc has after ``extract_features``,
``match_features``, ``pairs_from_*`` on a model, plus the queries' list and times.

The 2D–3D matches are the localizer's own SIFT matches: query keypoint i of a correspondence is
matched to one observation (map image, 2D point) of its 3D point. Pairs are stored in hloc's
current key, reversed, and in the old '_' key.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.tiny_map import tiny_map

_CACHE: dict[str, Any] = {}


@dataclass
class HlocFiles:
    dataset: Path  # the tiny store (its query images, cameras, times, ground truth)
    mapdir: Path  # presist map of the tiny store: its sparse/ is the model the h5 files index
    corr: dict  # image -> QueryCorrespondences the matches were built from
    sfm: Path  # the model (hloc's outputs/sfm)
    features: Path
    matches: Path
    pairs: Path  # query -> map image pairs (hloc's retrieval / loc pairs file)
    queries: Path  # queries_with_intrinsics.txt (COLMAP camera convention)
    query_times: Path  # CSV name,time (ISO 8601) of the queries
    map_times: Path  # CSV name,time (seconds) of the model's images
    images: Path  # the image folder (map and query images by their names)
    root: Path


def iso(t: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(t, dt.timezone.utc).replace(tzinfo=None).isoformat()


def hloc_files(tmp_path_factory: pytest.TempPathFactory) -> HlocFiles:
    key = str(tmp_path_factory.getbasetemp())
    if key in _CACHE:
        return _CACHE[key]
    import h5py

    from presist.mapping import PersistentMap
    from presist.mapping.dataset import load, opencv_to_colmap_params
    from presist.mapping.hloc_io import names_to_pair, names_to_pair_old
    from presist.reloc.correspondences import export_matches, read_correspondences

    ds_dir, priors, mapdir = tiny_map(tmp_path_factory)
    root = tmp_path_factory.mktemp("hloc_outputs")
    pm, ds = PersistentMap.load(mapdir), load(ds_dir)
    corr = read_correspondences(export_matches(pm, ds, root / "own.jsonl"))
    rec = pm.reconstruction
    feats, mats, pairs = root / "features.h5", root / "matches.h5", root / "pairs-loc.txt"
    lines = []  # hloc's parse_retrieval takes no comment lines
    with h5py.File(feats, "w") as f, h5py.File(mats, "w") as m:
        for im in rec.images.values():
            g = f.create_group(im.name)  # names with '/' become nested groups, as in hloc
            g.create_dataset("keypoints", data=np.array([p.xy for p in im.points2D]) - 0.5)
            g.create_dataset("descriptors", data=np.zeros((4, len(im.points2D)), np.float32))
        for qi, (q, c) in enumerate(sorted(corr.items())):
            f.create_group(q).create_dataset("keypoints", data=c.points2D)
            per_db: dict[int, list[tuple[int, int]]] = {}
            for i, pid in enumerate(c.point3D_ids.tolist()):
                el = rec.points3D[pid].track.elements[(i + qi) % len(rec.points3D[pid].track.elements)]
                per_db.setdefault(el.image_id, []).append((i, el.point2D_idx))
            for j, (iid, pairs_) in enumerate(sorted(per_db.items())):
                db = rec.images[iid].name
                how = j % 3
                if how == 1 and len({b for _, b in pairs_}) < len(pairs_):
                    how = 0  # two query keypoints on one map keypoint: matches0 of the map side holds one
                if how == 1:  # stored the other way round: matches0 indexed by the map image's keypoints
                    m0 = np.full(len(rec.images[iid].points2D), -1, np.int64)
                    for a, b in pairs_:
                        m0[b] = a
                    key = names_to_pair(db, q)
                else:
                    m0 = np.full(len(c.points2D), -1, np.int64)
                    for a, b in pairs_:
                        m0[a] = b
                    key = names_to_pair(q, db) if how == 0 else names_to_pair_old(q, db)
                g = m.create_group(key)
                g.create_dataset("matches0", data=m0.astype(np.int32))
                g.create_dataset("matching_scores0", data=(m0 > -1).astype(np.float32))
                lines.append(f"{q} {db}")
    pairs.write_text("\n".join(lines) + "\n\n")
    queries, qtimes, mtimes = root / "queries_with_intrinsics.txt", root / "query_times.csv", root / "map_times.csv"
    qlines, tlines = [], ["name,time"]
    for im in sorted(ds.by_role("query"), key=lambda im: im.name):
        cam = ds.cameras[im.camera]
        params = opencv_to_colmap_params(cam.model, cam.params)  # hloc's lists are COLMAP's convention
        qlines.append(f"{im.name} {cam.model} {cam.width} {cam.height} {' '.join(repr(v) for v in params)}")
        tlines.append(f"{im.name},{iso(im.time)}")
    queries.write_text("\n".join(qlines) + "\n")
    qtimes.write_text("\n".join(tlines) + "\n")
    names = {im.name for im in rec.images.values()}
    mtimes.write_text("name,time\n" + "".join(f"{im.name},{im.time!r}\n" for im in ds.images if im.name in names))
    _CACHE[key] = HlocFiles(ds_dir, mapdir, corr, mapdir / "sparse", feats, mats, pairs, queries, qtimes, mtimes,
                            ds_dir / "images", root)
    return _CACHE[key]
