"""``presist attach SPARSE_DIR ... --out MAPDIR``: persistence for a COLMAP / hloc model you already have.

No SfM is run. The model's own 2D observations (``points2D`` of its registered images) are the
track elements; masks, per-mask priors and image times give every 3D point the same prior and
filter ``presist map`` would give it for that model (the association, Weibull and filter-bank code
is ``presist map``'s own: :mod:`mapping.association`, :func:`mapping.build.init_filter_bank`).

Inputs, besides the model (text or binary; COLMAP, hloc or pycolmap wrote it):

* ``--images DIR``: the model's images, by the names in the model (only their headers are read
  unless ``--source`` needs pixels).
* ``--masks``: a folder in presist's mask format (``<name>.png`` uint16 ids + ``<name>.json``
  instances), or a COCO instance JSON file (``images[].file_name`` matched to the model's image
  names, exactly or by unique basename; ``annotations[]`` with polygon or RLE ``segmentation``,
  rasterized with pycocotools; the mask id is the annotation ``id`` (1..65535), the label its
  category ``name``; overlapping instances: the smaller one wins, as it is usually in front).
* ``--priors PRIORS_JSONL`` (mask ids as above) or ``--source table|constant|vis|lang ...`` to run a
  prior source on the masks (the rest of the command line goes to ``presist priors SOURCE``).
* ``--times TIMES``: CSV (``name,time`` header) or JSONL (``{"name", "time"}``); a time is seconds or
  an ISO 8601 date-time (seconds since 1970-01-01 UTC; without a zone read as UTC). Images not in
  the file use their EXIF DateTimeOriginal (camera wall clock, read as UTC; give query times on the
  same clock). An image with neither is an error listing it.
* or ``--dataset DATASET``: images, masks, times (and ground-truth poses for the Sim3) from a presist
  dataset, e.g. the one the model was built from.
* ``--database database.db`` (COLMAP; the model's keypoints must be its keypoints) or
  ``--hloc-features features.h5``: per-point descriptors (mean of the track's, unit-L2). Without
  them the map serves the pruning API and external correspondences (``presist localize
  --correspondences``), and plain ``presist localize`` says so. ``--descriptor-kind NAME`` (else the
  h5's ``extractor`` attribute or hloc's ``feats-<NAME>.h5`` file name) records their extractor in
  map.json: plain ``presist localize`` matches SIFT only and refuses other kinds.

Everything is gathered into a presist dataset in the work folder (``MAPDIR.work/dataset``: image
symlinks, masks, ``images.jsonl`` with the times), validated like any dataset, and MAPDIR is
written atomically.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from presist.mapping.association import (
    BACKGROUND_Q25,
    BACKGROUND_Q75,
    Observations,
    associate,
    mean_descriptors,
    observations_from_reconstruction,
)
from presist.mapping.build import PriorConfig
from presist.mapping.dataset import (
    CAMERA_MODELS,
    Camera,
    Dataset,
    DatasetError,
    ImageRecord,
    Instance,
    colmap_to_opencv_params,
)
from presist.mapping.persistent_map import PersistentMap
from presist.mapping.priors import duration_arg
from presist.mapping.times import TimesError, exif_time
from presist.mapping.times import read_times as _read_times

if TYPE_CHECKING:
    import pycolmap


class AttachError(ValueError):
    pass


@dataclass
class AttachConfig(PriorConfig):
    """Background prior and filter initialisation, as ``presist map``'s (:class:`PriorConfig`)."""

    _error: ClassVar[type[Exception]] = AttachError
    _what: ClassVar[str] = "attach option"


# ----------------------------------------------------------------------------- the model


def read_model(sparse_dir: str | os.PathLike) -> pycolmap.Reconstruction:
    """pycolmap.Reconstruction from a COLMAP model folder (text or binary), with a clear error."""
    import pycolmap

    p = Path(sparse_dir)
    have = {f.name for f in p.iterdir()} if p.is_dir() else set()
    if not ({"cameras.bin", "images.bin", "points3D.bin"} <= have or {"cameras.txt", "images.txt", "points3D.txt"} <= have):
        raise AttachError(f"{p}: not a COLMAP model folder (need cameras, images, points3D as .bin or .txt; "
                          "hloc writes it as sfm/ or sfm_superpoint+superglue/, COLMAP as sparse/0)")
    rec = pycolmap.Reconstruction()
    try:
        rec.read(p)
    except Exception as e:  # pycolmap raises RuntimeError/ValueError subclasses for broken files
        raise AttachError(f"{p}: COLMAP cannot read this model ({e})") from None
    if rec.num_points3D() == 0:
        raise AttachError(f"{p}: the model has no 3D points")
    return rec


def registered_names(rec: pycolmap.Reconstruction) -> list[str]:
    return sorted(im.name for im in rec.images.values() if im.has_pose)


def observations_from_model(rec: pycolmap.Reconstruction, image_names: Sequence[str]) -> Observations:
    """Track elements with their 2D positions from the model's own ``points2D`` (no database).

    Same rows, order and COLMAP pixel coordinates as
    :func:`mapping.association.observations_from_reconstruction` reads from a database, so the
    association that follows is the same.
    """
    return observations_from_reconstruction(rec, None, image_names)


def dataset_camera(cid: int, cam: pycolmap.Camera) -> Camera:
    """A model camera in presist's cameras.json convention (OpenCV pixels: principal point − 0.5)."""
    model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
    if model not in CAMERA_MODELS:
        raise AttachError(f"model camera {cid}: COLMAP model {model} is not one presist datasets take "
                          f"({', '.join(CAMERA_MODELS)}); undistort the model (colmap image_undistorter) first")
    params = colmap_to_opencv_params(model, np.asarray(cam.params))  # COLMAP pixel centres are at +0.5
    return Camera(str(cid), model, int(cam.width), int(cam.height), params)


# ----------------------------------------------------------------------------- times


def read_times(path: str | os.PathLike) -> dict[str, float]:
    """name -> seconds from a CSV (header ``name,time``) or JSONL (``{"name", "time"}``) file
    (:func:`mapping.times.read_times`, its errors as :class:`AttachError`)."""
    try:
        return _read_times(path)
    except TimesError as e:
        raise AttachError(str(e)) from None


def image_times(names: Sequence[str], images: Path, times: Mapping[str, float] | None,
                times_path: str | os.PathLike | None) -> tuple[dict[str, float], dict[str, int]]:
    """Per image: the times file's value, else EXIF; every image without either in one error."""
    out: dict[str, float] = {}
    missing: list[str] = []
    n_file = n_exif = 0
    for n in names:
        if times is not None and n in times:
            out[n] = times[n]
            n_file += 1
            continue
        t = exif_time(images / n)
        if t is None:
            missing.append(n)
        else:
            out[n] = t
            n_exif += 1
    if missing:
        src = f"not in {times_path} and " if times_path else ""
        raise AttachError(f"{len(missing)} model image(s) have no time ({src}no EXIF DateTimeOriginal), "
                          f"e.g. {missing[:5]}; give them in --times (CSV name,time or JSONL)")
    return out, {"from_times_file": n_file, "from_exif": n_exif}


# ----------------------------------------------------------------------------- masks


def _match_names(wanted: Sequence[str], given: Sequence[str]) -> dict[str, str]:
    """given name -> model name: exact, else by basename when it is unique among the model's."""
    exact = set(wanted)
    by_base: dict[str, list[str]] = {}
    for w in wanted:
        by_base.setdefault(Path(w).name, []).append(w)
    out = {}
    for g in given:
        if g in exact:
            out[g] = g
        elif len(by_base.get(Path(g).name, [])) == 1:
            out[g] = by_base[Path(g).name][0]
    return out


def read_coco(path: str | os.PathLike, names: Sequence[str]) -> dict[str, tuple[np.ndarray, list[Instance]]]:
    """Model image name -> (instance-id image, instances) from a COCO instance JSON (RLE or polygons)."""
    from pycocotools import mask as mask_utils

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise AttachError(f"{p}: not a readable JSON file ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("images"), list) or not isinstance(doc.get("annotations"), list):
        raise AttachError(f"{p}: not a COCO instance file (need 'images' and 'annotations' lists)")
    cats = {c.get("id"): str(c.get("name") or f"category {c.get('id')}") for c in doc.get("categories") or []
            if isinstance(c, dict)}
    imgs: dict[Any, dict] = {}
    for j, im in enumerate(doc["images"]):
        if not isinstance(im, dict) or "id" not in im or not isinstance(im.get("file_name"), str):
            raise AttachError(f"{p}: images[{j}]: needs 'id' and 'file_name'")
        if not all(isinstance(im.get(k), int) and im[k] > 0 for k in ("width", "height")):
            raise AttachError(f"{p}: images[{j}] ({im['file_name']}): width/height: positive integers needed")
        imgs[im["id"]] = im
    name_of = _match_names(names, [im["file_name"] for im in imgs.values()])
    per_image: dict[Any, list[tuple[int, dict]]] = {}
    for j, a in enumerate(doc["annotations"]):
        if not isinstance(a, dict) or a.get("image_id") not in imgs:
            raise AttachError(f"{p}: annotations[{j}]: image_id {a.get('image_id') if isinstance(a, dict) else a!r} "
                              "is not in 'images'")
        aid = a.get("id")
        if not isinstance(aid, int) or isinstance(aid, bool) or not 1 <= aid <= 65535:
            raise AttachError(f"{p}: annotations[{j}]: id {aid!r}: mask ids must be integers in 1..65535 "
                              "(presist masks are uint16; renumber the annotations)")
        if "segmentation" not in a:
            raise AttachError(f"{p}: annotations[{j}] (id {aid}): no 'segmentation'")
        per_image.setdefault(a["image_id"], []).append((j, a))
    out: dict[str, tuple[np.ndarray, list[Instance]]] = {}
    for iid, anns in per_image.items():
        im = imgs[iid]
        name = name_of.get(im["file_name"])
        if name is None:
            continue  # an image the model does not have
        h, w = im["height"], im["width"]
        layers = []
        for j, a in anns:
            seg = a["segmentation"]
            try:
                if isinstance(seg, list):  # polygons
                    rle = mask_utils.merge(mask_utils.frPyObjects(seg, h, w))
                elif isinstance(seg, dict) and isinstance(seg.get("counts"), list):  # uncompressed RLE
                    rle = mask_utils.frPyObjects(seg, h, w)
                elif isinstance(seg, dict) and isinstance(seg.get("counts"), (str, bytes)):
                    rle = dict(seg)
                    if isinstance(rle["counts"], str):
                        rle["counts"] = rle["counts"].encode()
                else:
                    raise ValueError("expected polygons (list) or RLE {size, counts}")
                with warnings.catch_warnings():  # pycocotools' numpy-2 copy= deprecation, not ours
                    warnings.simplefilter("ignore", DeprecationWarning)
                    m = mask_utils.decode(rle)
            except Exception as e:  # pycocotools raises bare Exceptions on malformed input
                raise AttachError(f"{p}: annotations[{j}] (id {a['id']}): segmentation: {e}") from None
            if m.shape[:2] != (h, w):
                raise AttachError(f"{p}: annotations[{j}] (id {a['id']}): RLE size {list(m.shape[:2])} "
                                  f"differs from its image {im['file_name']} ({h}x{w})")
            layers.append((int(m.sum()), a, m.reshape(h, w).astype(bool)))
        ids = np.zeros((h, w), dtype=np.uint16)
        seen: set[int] = set()
        for _, a, m in sorted(layers, key=lambda x: -x[0]):  # large first: the smaller instance stays on top
            if a["id"] in seen:
                raise AttachError(f"{p}: annotation id {a['id']} used twice in image {im['file_name']}")
            seen.add(a["id"])
            ids[m] = a["id"]
        insts = [Instance(int(a["id"]), cats.get(a.get("category_id"), f"category {a.get('category_id')}"))
                 for _, a in sorted(anns, key=lambda x: x[1]["id"])]
        out[name] = (ids, insts)
    return out


# ----------------------------------------------------------------------------- the attach dataset


def make_dataset(
    rec: pycolmap.Reconstruction,
    out: Path,
    images: str | os.PathLike,
    masks: str | os.PathLike | None,
    times_path: str | os.PathLike | None,
    name: str = "attach",
    log: Callable[[str], None] = print,
) -> tuple[Dataset, dict[str, Any]]:
    """A presist dataset view of the model's registered images (symlinks, masks, times) in ``out``."""
    from presist.mapping.dataset import load, write_dataset, write_mask

    images = Path(images).resolve()
    if not images.is_dir():
        raise AttachError(f"--images {images}: no such folder")
    names = registered_names(rec)
    absent = [n for n in names if not (images / n).is_file()]
    if absent:
        raise AttachError(f"--images {images}: {len(absent)} of the model's {len(names)} registered images are "
                          f"not there, e.g. {absent[:5]} (names are paths relative to the image folder, as in "
                          "the model's images file)")
    times = read_times(times_path) if times_path is not None else None
    t_of, t_info = image_times(names, images, times, times_path)
    cams: dict[str, Camera] = {}
    recs = []
    for n in names:
        im = rec.find_image_with_name(n)
        cid = int(im.camera_id)
        if str(cid) not in cams:
            cams[str(cid)] = dataset_camera(cid, rec.cameras[cid])
        recs.append(ImageRecord(n, "map", t_of[n], str(cid), "map", None))
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "masks"):
        if (out / sub).exists():
            shutil.rmtree(out / sub)  # a rerun rebuilds the view from the inputs
    for n in names:
        link = out / "images" / n
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(images / n, link)
    info: dict[str, Any] = {"images": str(images), "times": {"path": None if times_path is None else
                                                            str(Path(times_path).resolve()), **t_info}}
    n_masked = 0
    if masks is not None:
        mp = Path(masks).resolve()
        if mp.is_file():
            coco = read_coco(mp, names)
            for n, (ids, insts) in coco.items():
                write_mask(out, n, ids, insts)
            n_masked = len(coco)
            info["masks"] = {"path": str(mp), "format": "coco", "images_with_masks": n_masked}
        elif mp.is_dir():
            for n in names:
                png, js = mp / f"{n}.png", mp / f"{n}.json"
                if png.is_file() or js.is_file():
                    for src in (png, js):
                        dst = out / "masks" / src.relative_to(mp)
                        dst.parent.mkdir(parents=True, exist_ok=True)
                        if src.is_file():
                            os.symlink(src, dst)
                    n_masked += 1
            info["masks"] = {"path": str(mp), "format": "presist", "images_with_masks": n_masked}
        else:
            raise AttachError(f"--masks {mp}: neither a mask folder (<image>.png + <image>.json) nor a COCO JSON file")
        if n_masked == 0:
            log(f"--masks {mp}: no mask matches a model image name; every point gets the background prior")
    write_dataset(out, name, cams, recs,
                  extra_meta={"made_by": "presist attach"})
    try:
        ds = load(out)
    except DatasetError as e:
        raise AttachError(f"the inputs do not form a valid dataset (view in {out}): {e}") from None
    return ds, info


def dataset_from_existing(rec: pycolmap.Reconstruction, dataset: str | os.PathLike) -> tuple[Dataset, dict[str, Any]]:
    from presist.mapping.dataset import load

    ds = load(dataset)
    names = registered_names(rec)
    known = {im.name for im in ds.images}
    absent = [n for n in names if n not in known]
    if absent:
        raise AttachError(f"{ds.root / 'images.jsonl'}: {len(absent)} of the model's registered images are not "
                          f"listed, e.g. {absent[:5]} (the model's image names must be the dataset's)")
    return ds, {"dataset": str(ds.root.resolve())}


def run_prior_source(ds: Dataset, source: Sequence[str], out: Path) -> Path:
    """``presist priors SOURCE ATTACH_DATASET --out out ...`` on the attach dataset's masks."""
    from presist.mapping import priors as P

    if not source:
        raise AttachError("--source: name a source (table, constant, oracle, vis, lang, ...) and its options")
    argv = [source[0], str(ds.root), "--out", str(out), *source[1:]]
    rc = P.main(argv)
    if rc != 0:
        raise AttachError(f"--source: `presist priors {' '.join(argv)}` failed (exit {rc}, message above)")
    return out


# ----------------------------------------------------------------------------- descriptors


def hloc_descriptors(obs: Observations, features_h5: str | os.PathLike) -> np.ndarray:
    """Per-point mean of the track's hloc descriptors (each unit-L2), renormalized: (N, D) float32."""
    from presist.mapping.hloc_io import HlocFeatures

    acc: np.ndarray | None = None
    order = np.argsort(obs.image_idx, kind="stable")
    bounds = np.searchsorted(obs.image_idx[order], np.arange(len(obs.image_names) + 1))
    with HlocFeatures(features_h5) as f:
        for i, name in enumerate(obs.image_names):
            if bounds[i] == bounds[i + 1]:
                continue
            rows = order[bounds[i]: bounds[i + 1]]
            d = f.descriptors(name)
            if obs.point2D_idx[rows].max() >= len(d):
                raise AttachError(f"{features_h5}: {name} has {len(d)} keypoints but the model uses 2D point "
                                  f"{int(obs.point2D_idx[rows].max())} (features and model from different runs?)")
            if acc is None:
                acc = np.zeros((obs.num_points, d.shape[1]), dtype=np.float32)
            v = d[obs.point2D_idx[rows]]
            v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
            np.add.at(acc, obs.point_idx[rows], v)
    if acc is None:
        raise AttachError(f"{features_h5}: no observation of the model found")
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)


def hloc_descriptor_kind(features_h5: str | os.PathLike, desc: np.ndarray, given: str | None) -> dict[str, str]:
    """map.json's ``extractor`` (and where it came from) of hloc descriptors: ``given``
    (``--descriptor-kind``), else what the h5 says (:func:`mapping.hloc_io.features_extractor`), else
    ``unknown``. Plain ``presist localize`` matches only SIFT kinds; SIFT descriptors are non-negative
    histograms, so a SIFT kind with negative values (HardNet, SOSNet, ...) is an error."""
    from presist.mapping.features import SIFT_EXTRACTORS
    from presist.mapping.hloc_io import features_extractor

    if given is not None:
        kind, source = given.strip().lower(), "--descriptor-kind"
        if not kind:
            raise AttachError("--descriptor-kind: empty (name the extractor: sift, superpoint, sosnet, ...)")
    else:
        kind, source = features_extractor(features_h5)
        if kind is None:
            kind, source = "unknown", (f"{Path(features_h5).name} names no extractor (no 'extractor' attribute, "
                                       "not hloc's feats-<extractor>.h5); give --descriptor-kind")
    if kind in SIFT_EXTRACTORS and (desc.shape[1] != 128 or float(desc.min()) < -1e-6):
        what = f"{desc.shape[1]}-D" if desc.shape[1] != 128 else "negative values"
        raise AttachError(f"{features_h5}: descriptors have {what}, so they are not SIFT (SIFT's are 128 "
                          f"non-negative histogram bins), but {source} says {kind!r}; give --descriptor-kind "
                          "with their extractor (e.g. hardnet, sosnet)")
    return {"extractor": kind, "extractor_from": source}


def database_descriptors(obs: Observations, database: str | os.PathLike) -> np.ndarray:
    import pycolmap

    db_path = Path(database)
    if not db_path.is_file():
        raise AttachError(f"--database {db_path}: no such file")
    with pycolmap.Database.open(db_path) as db:
        ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        missing = [n for n in obs.image_names if n not in ids]
        if missing:
            raise AttachError(f"--database {db_path}: {len(missing)} model images are not in it, e.g. {missing[:5]}")
        for i, n in enumerate(obs.image_names):
            rows = obs.image_idx == i
            if rows.any() and obs.point2D_idx[rows].max() >= db.num_keypoints_for_image(ids[n]):
                raise AttachError(f"--database {db_path}: {n} has fewer keypoints than the model's 2D points "
                                  "(the model was not built from this database)")
    return mean_descriptors(obs, db_path, ids)


# ----------------------------------------------------------------------------- attach


def attach(
    sparse_dir: str | os.PathLike,
    out: str | os.PathLike,
    *,
    images: str | os.PathLike | None = None,
    masks: str | os.PathLike | None = None,
    times: str | os.PathLike | None = None,
    dataset: str | os.PathLike | None = None,
    priors: str | os.PathLike | None = None,
    source: Sequence[str] | None = None,
    database: str | os.PathLike | None = None,
    hloc_features: str | os.PathLike | None = None,
    descriptor_kind: str | None = None,
    config: AttachConfig | Mapping[str, Any] | None = None,
    work: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
) -> PersistentMap:
    """Persistence for an existing COLMAP model: MAPDIR ``out`` (model + persistence + optional descriptors)."""
    from presist.mapping.build import align_to_ground_truth, init_filter_bank, read_prior_map
    from presist.persistence.weibull import weibull_from_quantiles

    cfg = AttachConfig.from_any(config)
    t_total = time.perf_counter()
    timings: dict[str, float] = {}
    out = Path(out)
    work = Path(work) if work is not None else out.parent / f"{out.name}.work"
    if priors is not None and source:
        raise AttachError("give --priors or --source, not both")
    if database is not None and hloc_features is not None:
        raise AttachError("give --database or --hloc-features, not both")
    if descriptor_kind is not None and hloc_features is None:
        raise AttachError("--descriptor-kind names the extractor of --hloc-features descriptors (a --database "
                          "holds COLMAP's SIFT); give --hloc-features too")
    if dataset is not None and (images is not None or masks is not None or times is not None):
        raise AttachError("--dataset brings images, masks and times: do not also give --images/--masks/--times")
    if dataset is None and images is None:
        raise AttachError("give --images DIR (with --masks, --times) or --dataset DATASET")

    t = time.perf_counter()
    rec = read_model(sparse_dir)
    timings["read_model_s"] = time.perf_counter() - t
    if dataset is not None:
        ds, inputs = dataset_from_existing(rec, dataset)
    else:
        ds, inputs = make_dataset(rec, work / "dataset", images, masks, times,
                                  name=f"attach:{Path(sparse_dir).resolve().name}", log=log)
    names = registered_names(rec)
    by_name = {im.name: im for im in ds.images}

    prior_table: dict[tuple[str, int], tuple[float, float]] = {}
    prior_info: dict[str, Any] = {"path": None, "lines": 0, "sources": {}}
    if source:
        t = time.perf_counter()
        priors = run_prior_source(ds, source, work / "priors.jsonl")
        timings["prior_source_s"] = time.perf_counter() - t
    masks_ = [ds.load_mask(n) for n in names]
    has_masks = any(m is not None for m in masks_)
    if priors is not None:
        prior_table, prior_info = read_prior_map(priors, ds)
    if not has_masks:
        log("no instance masks on the model's images: every point gets the background prior")
    elif priors is None:
        log("no --priors/--source given: every point gets the background prior")
    keys = [(n, i) for n in names for i in sorted(ds.instances(n))]
    without = [k for k in keys if k not in prior_table] if priors is not None else []
    if without:
        log(f"{len(without)} of {len(keys)} masks have no line in {priors} and do not vote "
            f"(first: {without[0][0]} mask {without[0][1]})")

    t = time.perf_counter()
    obs = observations_from_model(rec, names)
    timings["observations_s"] = time.perf_counter() - t
    t = time.perf_counter()
    assoc = associate(obs, masks_, prior_table, (cfg.background_q25, cfg.background_q75))
    timings["S_T_s"] = time.perf_counter() - t

    t = time.perf_counter()
    k, lam = weibull_from_quantiles(assoc.q25, assoc.q75)
    obs_time = np.array([by_name[n].time for n in names], dtype=np.float64)[obs.image_idx]
    bank = init_filter_bank(np.asarray(k), np.asarray(lam), obs.point_idx, obs_time, cfg.p_miss, cfg.p_false)
    timings["filter_s"] = time.perf_counter() - t

    t = time.perf_counter()
    desc: np.ndarray | None = None
    desc_meta: dict[str, Any] = {"kind": "none",
                                 "note": "attached without --database/--hloc-features: pruning API and "
                                         "`presist localize --correspondences` only"}
    if database is not None:
        desc = database_descriptors(obs, database)
        desc_meta = {"kind": "mean of track SIFT descriptors from the COLMAP database, unit-L2, x512, uint8",
                     "dtype": "uint8", "database": str(Path(database).resolve()),
                     "extractor": "sift", "extractor_from": "COLMAP database"}
    elif hloc_features is not None:
        desc = hloc_descriptors(obs, hloc_features)
        desc_meta = {"kind": f"mean of track hloc descriptors, unit-L2, float32, {desc.shape[1]}-D",
                     "dtype": "float32", "dim": int(desc.shape[1]), "hloc_features": str(Path(hloc_features).resolve()),
                     **hloc_descriptor_kind(hloc_features, desc, descriptor_kind)}
    timings["descriptors_s"] = time.perf_counter() - t

    sim3, align = align_to_ground_truth(rec, ds)
    cam_ids = {str(int(rec.find_image_with_name(n).camera_id)): int(rec.find_image_with_name(n).camera_id)
               for n in names}
    if dataset is not None:  # the dataset's camera ids name the model's cameras
        cam_ids = {}
        for n in names:
            cam_ids.setdefault(by_name[n].camera, int(rec.find_image_with_name(n).camera_id))
    times_ = [by_name[n].time for n in names]
    counts = {
        "model_images": int(len(rec.images)),
        "registered_images": len(names),
        "points": obs.num_points,
        "observations": int(len(obs.point_idx)),
        "masks": len(keys),
        "masks_without_prior": len(without),
        "mask_observations_without_prior": assoc.missing_prior_obs,
        **assoc.stats,
    }
    meta = {
        "made_by": "presist attach",
        "model": {"path": str(Path(sparse_dir).resolve())},
        "dataset": {"path": str(ds.root.resolve()), "name": ds.name},
        "inputs": inputs,
        "priors": {**prior_info, "masks_without_prior": len(without),
                   "first_without_prior": list(without[0]) if without else None,
                   "source_argv": list(source) if source else None},
        "background_prior": {"q25": cfg.background_q25, "q75": cfg.background_q75},
        "filter": {"p_miss": cfg.p_miss, "p_false": cfg.p_false,
                   "init": "t0 = first map observation; one detection per distinct observation time"},
        "descriptors": desc_meta,
        "cameras": cam_ids,
        "map_time": float(max(times_)),
        "map_time_start": float(min(times_)),
        "poses": "model",
        "alignment": align,
        "counts": counts,
        "config": asdict(cfg),
        "work": str(work.resolve()),
        "timings": timings,
    }
    pmap = PersistentMap(root=out, reconstruction=rec, point_ids=obs.point_ids, xyz=obs.xyz, q25=assoc.q25,
                         q75=assoc.q75, k=bank.k, lam=bank.lam, t0=bank.t0, votes=assoc.votes, bank=bank,
                         descriptors=desc, sim3=sim3, meta=meta)
    timings["total_s"] = time.perf_counter() - t_total
    pmap.save(out)
    return pmap


# ----------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sparse", metavar="SPARSE_DIR", help="COLMAP model folder (text or binary; COLMAP, hloc, pycolmap)")
    parser.add_argument("--out", required=True, metavar="MAPDIR", help="output map folder")
    i = parser.add_argument_group("images, masks, times (or --dataset)")
    i.add_argument("--images", metavar="DIR", help="folder holding the model's images by their model names")
    i.add_argument("--masks", metavar="DIR|COCO_JSON",
                   help="presist masks folder (<name>.png uint16 + <name>.json) or a COCO instance JSON (RLE/polygons)")
    i.add_argument("--times", metavar="TIMES", help="CSV (name,time) or JSONL ({name, time}); seconds or ISO 8601. "
                   "Images not listed use EXIF DateTimeOriginal")
    i.add_argument("--dataset", metavar="DATASET", help="take images, masks, times (and poses for the Sim3) from a "
                   "presist dataset instead")
    p = parser.add_argument_group("priors")
    p.add_argument("--priors", metavar="PRIORS_JSONL", help="per-mask priors (image, mask_id, q25, q75)")
    p.add_argument("--source", nargs=argparse.REMAINDER, metavar="SOURCE ...",
                   help="run `presist priors SOURCE` on the masks; everything after it is that source's options, "
                        "so put it last (e.g. --source table --table T.json)")
    p.add_argument("--background-q25", type=duration_arg, default=BACKGROUND_Q25, metavar="DURATION",
                   help="prior of points on no mask (default 30 days)")
    p.add_argument("--background-q75", type=duration_arg, default=BACKGROUND_Q75, metavar="DURATION",
                   help="(default 1 year)")
    p.add_argument("--p-miss", type=float, default=AttachConfig.p_miss,
                   help=f"persistence filter: missed-detection probability of a map observation ({AttachConfig.p_miss:g})")
    p.add_argument("--p-false", type=float, default=AttachConfig.p_false,
                   help=f"persistence filter: false-alarm probability ({AttachConfig.p_false:g})")
    d = parser.add_argument_group("descriptors (optional; needed by plain `presist localize`)")
    d.add_argument("--database", metavar="DATABASE_DB", help="the COLMAP database the model was built from")
    d.add_argument("--hloc-features", metavar="FEATURES_H5", help="hloc features.h5 of the model's images")
    d.add_argument("--descriptor-kind", metavar="NAME",
                   help="extractor of the --hloc-features descriptors (sift, superpoint, sosnet, hardnet, ...; default: "
                        "the h5's 'extractor' attribute, else hloc's feats-<NAME>.h5 file name, else unknown); "
                        "plain `presist localize` matches only sift")
    parser.add_argument("--work", metavar="DIR", help="where the dataset view and --source priors go (default MAPDIR.work)")


def run(args: argparse.Namespace) -> int:
    from presist.mapping.hloc_io import HlocFormatError
    from presist.mapping.persistent_map import MapError

    try:
        cfg = AttachConfig(background_q25=args.background_q25, background_q75=args.background_q75,
                           p_miss=args.p_miss, p_false=args.p_false)
        pmap = attach(args.sparse, args.out, images=args.images, masks=args.masks, times=args.times,
                      dataset=args.dataset, priors=args.priors, source=args.source, database=args.database,
                      hloc_features=args.hloc_features, descriptor_kind=args.descriptor_kind, config=cfg,
                      work=args.work)
    except (AttachError, DatasetError, HlocFormatError, MapError, ValueError) as e:
        print(f"presist attach: error: {e}", file=sys.stderr)
        return 2
    m = pmap.meta
    c = m["counts"]
    print(f"presist attach: {c['registered_images']} images, {c['points']} points ({c['points_with_prior']} with a "
          f"mask prior, {c['points_background']} background), descriptors: {m['descriptors']['kind'].split(',')[0]}"
          f"{' (' + m['descriptors']['extractor'] + ')' if m['descriptors'].get('extractor') else ''}; "
          f"S_T time {1000 * m['timings']['S_T_s']:.1f} ms → {pmap.root}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "attach", argv)


if __name__ == "__main__":
    sys.exit(main())
