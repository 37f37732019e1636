"""Extend a map presist did not build: a plain pycolmap model of 40 fox photos, attached, extended by 5 more.

    python scripts/check_extend_fox.py [--fox ../shared/data/fox] [--work /tmp/check_extend_fox] [--n 40 --more 5]
        [--out docs/results/maintenance/fox.json]

The first ``--n`` fox frames (resized to 540 px wide; transforms.json gives their poses, used only to
measure) are session ``s0``: pycolmap's own extract_features / match_exhaustive / incremental_mapping
build the model (no presist code in the SfM), ``presist attach --dataset --database`` gives it
persistence. The next ``--more`` frames are session ``s1`` (later times, no odometry):
``presist extend`` registers them by matching their SIFT to the attached map's points. Prints and
saves how many registered, their inliers, the new points, and their poses against transforms.json
through the attached map's Sim3.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import provenance  # noqa: E402

SHARED = Path(os.environ.get("PRESIST_SHARED_DATA") or ROOT.parent / "shared" / "data")


def fox_dataset(fox: Path, out: Path, n: int, more: int, width: int = 540) -> Path:
    """The first n + more fox frames as a presist dataset: n in session s0, the rest in s1 (a day later)."""
    import cv2

    from presist.mapping import dataset as D

    doc = json.loads((fox / "transforms.json").read_text())
    W = int(doc["w"])
    s = width / W
    h = round(int(doc["h"]) * s)
    cx, cy = (doc["cx"] + 0.5) * s - 0.5, (doc["cy"] + 0.5) * s - 0.5
    cam = D.Camera("fox", "OPENCV", width, h, [doc["fl_x"] * s, doc["fl_y"] * s, cx, cy,
                                               doc["k1"], doc["k2"], doc["p1"], doc["p2"]])
    frames = [f for f in sorted(doc["frames"], key=lambda f: f["file_path"]) if (fox / f["file_path"]).is_file()]
    if len(frames) < n + more:
        raise SystemExit(f"{fox}: {len(frames)} frames with an image, need {n + more}")
    (out / "images").mkdir(parents=True, exist_ok=True)
    recs = []
    for i, f in enumerate(frames[: n + more]):
        name = Path(f["file_path"]).name
        if not (out / "images" / name).exists():
            img = cv2.imread(str(fox / f["file_path"]))
            cv2.imwrite(str(out / "images" / name), cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
        c2w = np.asarray(f["transform_matrix"], dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])
        later = i >= n
        recs.append(D.ImageRecord(name, "s1" if later else "s0", (86400.0 if later else 0.0) + 10.0 * i, "fox", "map",
                                  np.linalg.inv(c2w)[:3]))
    D.write_dataset(out, "fox", [cam], recs)
    return out


def plain_pycolmap(ds_root: Path, names: list[str], work: Path) -> tuple[Path, Path]:
    """pycolmap SfM of ``names`` alone: database + sparse/0 (reused when present)."""
    import pycolmap

    db, sparse = work / "database.db", work / "sparse"
    if not (sparse / "0" / "points3D.bin").exists():
        work.mkdir(parents=True, exist_ok=True)
        if db.exists():
            db.unlink()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "OPENCV"
        pycolmap.extract_features(db, ds_root / "images", image_names=names,
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
        pycolmap.match_exhaustive(db)
        sparse.mkdir(exist_ok=True)
        if not pycolmap.incremental_mapping(db, ds_root / "images", sparse):
            raise SystemExit("pycolmap registered no model")
    return db, sparse / "0"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fox", type=Path, default=SHARED / "fox")
    ap.add_argument("--work", type=Path, default=Path("/tmp/check_extend_fox"))
    ap.add_argument("--n", type=int, default=40, help="photos in the attached model (40)")
    ap.add_argument("--more", type=int, default=5, help="photos the extend adds (5)")
    ap.add_argument("--out", type=Path, metavar="FILE.json", help="also save the numbers with the command and machine")
    a = ap.parse_args(argv)
    run_meta = provenance.run_info(None if argv is None else [sys.argv[0], *argv])
    if not (a.fox / "transforms.json").is_file():
        raise SystemExit(f"fox photos not found at {a.fox} (--fox or $PRESIST_SHARED_DATA)")
    from presist.mapping import PersistentMap
    from presist.mapping import dataset as D
    from presist.mapping.attach import attach
    from presist.mapping.sfm import quiet_colmap

    quiet_colmap(False)
    ds_root = fox_dataset(a.fox, a.work / "dataset", a.n, a.more)
    ds = D.load(ds_root)
    s0 = [im.name for im in ds.images if im.session == "s0"]
    t = time.perf_counter()
    db, sparse = plain_pycolmap(ds_root, s0, a.work / "colmap")
    t_sfm = time.perf_counter() - t
    mapdir, newmap = a.work / "map40", a.work / "map45"
    attach(sparse, mapdir, dataset=ds_root, database=db, work=a.work / "attach.work", log=lambda s: None)
    pmap = PersistentMap.load(mapdir)
    t = time.perf_counter()
    new = pmap.extend(ds, "s1", newmap, work=a.work / "map45.work", log=print)
    t_ext = time.perf_counter() - t
    x = new.meta["extensions"][-1]
    row = {"model_images": pmap.reconstruction.num_reg_images(), "model_points": len(pmap),
           "session_images": x["images"], "registered": x["registered_by_features"], "inliers_median": x["inliers_median"],
           "old_points_seen": x["old_points_detected"], "misses": x["misses"], "new_points": x["new_points"],
           "alignment": x["alignment"], "attached_alignment": pmap.meta.get("alignment"),
           "sfm_s": t_sfm, "extend_s": t_ext, "extend_cpu_s": x["timings"]["cpu_s"]}
    print(json.dumps(row, indent=1, default=float))
    if a.out is not None:
        provenance.write_json(a.out, {"run": provenance.finish(run_meta), **row})
    return 0 if x["registered_by_features"] == x["images"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
