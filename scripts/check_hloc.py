"""Check the hloc user's path with hloc's own code on an hloc-built model of real photos.

    PYTHONPATH=HLOC_CHECKOUT python scripts/check_hloc.py [--images ../shared/data/sacre_coeur/mapping]
        [--queries 2] [--work /tmp/check_hloc] [--out docs/results/hloc/sacre_coeur.json]

hloc is not on PyPI (clone it; its DoG extractor imports kornia): this script needs ``import hloc``.
hloc builds the model as its demo does, with the extractor and matcher that need no downloaded
weights: DoG + RootSIFT (``extract_features.confs["sift"]`` with COLMAP's default peak threshold
and one upsampled octave, see SIFT_CONF), mutual nearest neighbours with the
ratio test (``match_features.confs["NN-ratio"]``), exhaustive pairs, ``reconstruction.main`` on all
photos but the last ``--queries`` (in name order), which become the queries (exhaustive pairs to
the model's images; their cameras calibrated as hloc's benchmark lists are: the intrinsics a second
hloc model, of all the photos, refines for them). The photos carry no usable
dates, so the model's images get times one day apart and the queries two days after the last (as
ISO 8601 strings); there are no masks, so every point has the background prior and nothing is
pruned at the default threshold: this checks the path and the agreement with hloc, not pruning.

Then the user's path, as the docs write it: ``presist attach`` of hloc's model with the features
(extractor recorded from the file name), ``presist dataset from-hloc`` of the queries (no images),
and three localizations compared with hloc's own ``localize_sfm.main()`` (seeded RANSAC):
``presist.reloc.hloc.localize_sfm`` at threshold 0 and 0.25 with hloc's steps and with
``reloc.hloc_port`` (results files compared byte for byte), ``presist localize --hloc`` (presist's
EPnP RANSAC on the same correspondences: rotation / centre differences to hloc's pose), and the
same with hloc's camera parameters copied unchanged (the +0.5 principal point the dataset command
converts). Plain ``presist localize`` (SIFT) runs on the attached map with the query images, and
must refuse the same map re-attached with ``--descriptor-kind hardnet``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PRESIST_SHARED_DATA") or ROOT.parent / "shared" / "data")
SEEDED = {"estimation": {"ransac": {"max_error": 12.0, "random_seed": 0}}}
# hloc's "sift" conf (DoG + RootSIFT) with COLMAP's default peak threshold and one upsampled octave:
# its own (peak 0.01, no upsampling) finds ~2000 keypoints on these ~1024 px photos and registers 3 of 8.
SIFT_CONF = {"output": "feats-sift-dense", "model": {"name": "dog", "options": {"first_octave": -1,
                                                                                "peak_threshold": 0.02 / 3}},
             "preprocessing": {"grayscale": True, "resize_max": 1600}}
DAY = 86400.0
T0 = 1714554000.0  # 2024-05-01T09:00:00Z


def iso(t: float) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(t, dt.timezone.utc).replace(tzinfo=None).isoformat()


def hloc_model(images: Path, work: Path, n_queries: int) -> dict[str, Any]:
    """hloc's outputs: features, pairs, matches, the sfm model, the query list (skipped when present)."""
    import pycolmap
    from hloc import extract_features, match_features, pairs_from_exhaustive, reconstruction

    names = sorted(p.name for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    refs, queries = names[:-n_queries], names[-n_queries:]
    feats, matches = work / "feats-sift-dense.h5", work / "matches.h5"
    sfm_pairs, loc_pairs, sfm = work / "pairs-sfm.txt", work / "pairs-loc.txt", work / "sfm"
    t = time.perf_counter()
    if not (sfm / "points3D.bin").exists():
        work.mkdir(parents=True, exist_ok=True)
        extract_features.main(SIFT_CONF, images, image_list=names, feature_path=feats)
        pairs_from_exhaustive.main(sfm_pairs, image_list=refs)
        match_features.main(match_features.confs["NN-ratio"], sfm_pairs, features=feats, matches=matches)
        rec = reconstruction.main(sfm, images, sfm_pairs, feats, matches, image_list=refs)
        if rec is None:
            raise SystemExit("hloc reconstructed no model")
        pairs_from_exhaustive.main(loc_pairs, image_list=queries, ref_list=refs)
        match_features.main(match_features.confs["NN-ratio"], loc_pairs, features=feats, matches=matches)
    # Calibrated query cameras, as hloc's benchmarks list them: the intrinsics an hloc model of all the
    # photos refines for the query photos (their EXIF-guessed focal length leaves the pose ill-conditioned).
    all_pairs, sfm_all = work / "pairs-all.txt", work / "sfm_all"
    if not (sfm_all / "points3D.bin").exists():
        pairs_from_exhaustive.main(all_pairs, image_list=names)
        match_features.main(match_features.confs["NN-ratio"], all_pairs, features=feats, matches=matches)
        reconstruction.main(sfm_all, images, all_pairs, feats, matches, image_list=names)
    calib = pycolmap.Reconstruction(sfm_all)
    lines = []
    for q in queries:
        im = calib.find_image_with_name(q)
        cam = calib.cameras[im.camera_id] if im is not None and im.has_pose else pycolmap.infer_camera_from_image(images / q)
        lines.append(f"{q} {cam.model.name} {cam.width} {cam.height} {' '.join(map(repr, map(float, cam.params)))}")
    (work / "queries_with_intrinsics.txt").write_text("\n".join(lines) + "\n")
    rec = pycolmap.Reconstruction(sfm)
    reg = sorted(im.name for im in rec.images.values() if im.has_pose)
    (work / "map_times.csv").write_text("name,time\n" + "".join(f"{n},{iso(T0 + i * DAY)}\n" for i, n in enumerate(reg)))
    t_q = T0 + (len(reg) + 1) * DAY
    (work / "query_times.csv").write_text("name,time\n" + "".join(f"{q},{iso(t_q + i * 3600)}\n"
                                                                  for i, q in enumerate(queries)))
    return {"images": len(names), "model_images": len(refs), "registered": len(reg), "points": rec.num_points3D(),
            "queries": queries, "hloc_s": time.perf_counter() - t}


def rot_center_diff(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(rotation angle in degrees, camera-centre distance in model units) between two cam_from_world 3x4."""
    R = a[:, :3] @ b[:, :3].T
    ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    ca, cb = -a[:, :3].T @ a[:, 3], -b[:, :3].T @ b[:, 3]
    return ang, float(np.linalg.norm(ca - cb))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--images", type=Path, default=SHARED / "sacre_coeur" / "mapping")
    ap.add_argument("--queries", type=int, default=2, help="the last N photos (name order) are the queries")
    ap.add_argument("--work", type=Path, default=Path("/tmp/check_hloc"))
    ap.add_argument("--out", type=Path, help="write the run file (docs/results/hloc/sacre_coeur.json)")
    a = ap.parse_args(argv)
    try:
        import hloc
        from hloc import localize_sfm as hloc_L
    except ImportError as e:
        print(f"check_hloc: needs hloc importable ({e}): clone https://github.com/cvg/Hierarchical-Localization, "
              "put it on PYTHONPATH (DoG needs kornia)", file=sys.stderr)
        return 2
    if not a.images.is_dir():
        print(f"check_hloc: {a.images}: no such folder", file=sys.stderr)
        return 2
    sys.path.insert(0, str(ROOT / "scripts"))
    import provenance

    from presist.mapping import PersistentMap
    from presist.mapping.hloc_io import read_poses
    from presist.reloc import cli
    from presist.reloc.hloc import localize_sfm

    run = provenance.run_info(argv)
    w = a.work
    info = hloc_model(a.images, w, a.queries)
    feats, matches, pairs, qlist = (w / "feats-sift-dense.h5", w / "matches.h5", w / "pairs-loc.txt",
                                    w / "queries_with_intrinsics.txt")
    for d in ("map", "map_hardnet", "queries", "queries_raw_pp", "queries_img", "out"):
        shutil.rmtree(w / d, ignore_errors=True)
    (w / "out").mkdir()
    checks: dict[str, Any] = {}

    def presist(*args: Any) -> int:
        return cli.main([str(x) for x in args])

    checks["attach_rc"] = presist("attach", w / "sfm", "--images", a.images, "--times", w / "map_times.csv",
                                  "--hloc-features", feats, "--out", w / "map")
    pm = PersistentMap.load(w / "map")
    checks["extractor"] = pm.meta["descriptors"]["extractor"]
    checks["dataset_rc"] = presist("dataset", "from-hloc", qlist, "--times", w / "query_times.csv", "--out", w / "queries")

    # hloc's own main(), twice seeded and twice with pycolmap's default seed (-1)
    out = w / "out"
    for k in ("a", "b"):
        hloc_L.main(w / "sfm", qlist, pairs, feats, matches, out / f"hloc_seeded_{k}.txt", config=SEEDED)
        hloc_L.main(w / "sfm", qlist, pairs, feats, matches, out / f"hloc_default_{k}.txt")
    ref = (out / "hloc_seeded_a.txt").read_text()
    checks["hloc_seeded_repeatable"] = ref == (out / "hloc_seeded_b.txt").read_text()
    checks["hloc_default_seed_repeatable"] = ((out / "hloc_default_a.txt").read_text()
                                              == (out / "hloc_default_b.txt").read_text())
    same: dict[str, bool] = {}
    for backend in ("hloc", "port"):
        for thr in (0.0, 0.25):
            r = out / f"presist_{backend}_{thr:g}.txt"
            localize_sfm(w / "sfm", qlist, pairs, feats, matches, r, config=SEEDED, persistent_map=w / "map",
                         times=w / "query_times.csv", threshold=thr, backend=backend)
            same[f"{backend}@{thr:g}"] = r.read_text() == ref
    checks["localize_sfm_equals_hloc_main"] = same

    # presist localize --hloc on the dataset from hloc's list, and on one with hloc's params copied unchanged
    raw = w / "queries_raw_pp"
    shutil.copytree(w / "queries", raw)
    cams = json.loads((raw / "cameras.json").read_text())
    from presist.mapping.hloc_io import read_queries_with_intrinsics

    hq = read_queries_with_intrinsics(qlist)
    by_params = {tuple(c["params"]): cid for cid, c in cams.items()}
    from presist.mapping.dataset import colmap_to_opencv_params

    for q in hq:
        cid = by_params[tuple(colmap_to_opencv_params(q.model, q.params))]
        cams[cid]["params"] = list(q.params)  # the mistake: COLMAP's principal point in cameras.json
    (raw / "cameras.json").write_text(json.dumps(cams))
    rows: dict[str, dict[str, Any]] = {}
    for tag, ds in (("converted", w / "queries"), ("raw_pp", raw)):
        res = out / f"localize_{tag}.jsonl"
        checks[f"localize_{tag}_rc"] = presist("localize", w / "map", ds, "--hloc", feats, matches, pairs,
                                               "--max-error", 12, "--out", res)
        for line in res.read_text().splitlines():
            r = json.loads(line)
            rows.setdefault(r["image"], {})[tag] = r
    hloc_poses = read_poses(out / "hloc_seeded_a.txt")
    with open(out / "hloc_seeded_a.txt_logs.pkl", "rb") as f:
        import pickle

        hlogs = pickle.load(f)["loc"]
    per_query = []
    for q in info["queries"]:
        hl = hlogs[q]["PnP_ret"]
        row: dict[str, Any] = {"image": q, "correspondences": len(hlogs[q]["points3D_ids"]),
                               "hloc_inliers": None if hl is None else int(hl["num_inliers"])}
        for tag in ("converted", "raw_pp"):
            r = rows.get(q, {}).get(tag)
            row[f"{tag}_inliers"] = None if r is None else r["n_inliers"]
            if r is not None and r["success"] and r["cam_from_map"] is not None and hl is not None:
                # presist reports cam_from_map: the map frame is the model's (no Sim3 without ground truth)
                row[f"{tag}_rot_deg"], row[f"{tag}_center"] = rot_center_diff(np.array(r["cam_from_map"]),
                                                                             hloc_poses[q])
        c, rp = rows.get(q, {}).get("converted"), rows.get(q, {}).get("raw_pp")
        if c and rp and c["cam_from_map"] and rp["cam_from_map"]:
            row["pp_shift_rot_deg"], row["pp_shift_center"] = rot_center_diff(np.array(c["cam_from_map"]),
                                                                             np.array(rp["cam_from_map"]))
        per_query.append(row)

    # plain presist localize (SIFT) with the query images; refused for a non-SIFT kind
    checks["dataset_images_rc"] = presist("dataset", "from-hloc", qlist, "--times", w / "query_times.csv",
                                          "--images", a.images, "--out", w / "queries_img")
    checks["plain_sift_rc"] = presist("localize", w / "map", w / "queries_img", "--out", out / "plain.jsonl")
    plain = [json.loads(x) for x in (out / "plain.jsonl").read_text().splitlines()] if checks["plain_sift_rc"] == 0 else []
    checks["plain_sift_localized"] = sum(r["success"] for r in plain)
    presist("attach", w / "sfm", "--images", a.images, "--times", w / "map_times.csv", "--hloc-features", feats,
            "--descriptor-kind", "hardnet", "--out", w / "map_hardnet")
    checks["plain_hardnet_rc"] = presist("localize", w / "map_hardnet", w / "queries_img", "--out", out / "hn.jsonl")

    doc = {"run": provenance.finish(run), "hloc_version": getattr(hloc, "__version__", None),
           "images": str(a.images), "model": info, "checks": checks, "queries": per_query}
    print(json.dumps({"checks": checks, "queries": per_query}, indent=1, default=float))
    if a.out:
        provenance.write_json(a.out, doc)
    ok = (all(same.values()) and checks["extractor"] == "sift" and checks["plain_hardnet_rc"] == 2
          and checks["localize_converted_rc"] == 0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
