"""PreSIST-Vis on datasets: ``presist priors vis`` (predict) and ``presist vis train`` (train).

``presist priors vis DATASET --out priors.jsonl [--checkpoint CKPT]`` predicts (q25, q75) and a
confidence for every instance mask (map images by default) with one forward pass per image and
writes the shared priors format (``source: "vis"``). Without ``--checkpoint`` it uses the small
offline model shipped in ``persistence/data/vis_default.pt``. The file is rewritten (atomically)
as images finish, so an interrupted run resumes with the images not yet in it.

``presist vis train DATASET [DATASET ...] --priors P [P ...] --out CKPT`` trains a model on the
priors files (one per dataset: PreSIST-Lang pseudo-labels, or ``oracle`` on synthetic stores).

This module turns datasets + priors files into the plain arrays of ``persistence.vis``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from presist.mapping.dataset import Dataset, DatasetError, load
from presist.persistence.priors_file import PriorRecord, PriorsFileError, read_priors, write_priors

__all__ = ["add_arguments", "demo_checkpoint", "load_training_images", "model_summary", "offline_training_data",
           "predict_dataset", "run", "train_offline", "train_on_datasets"]

SOURCE_HELP = {"vis": "PreSIST-Vis: a ViT predicts (q25, q75, confidence) per mask from the image (offline default model shipped)"}
ROLES = ("map", "query", "all")
FLUSH_EVERY_S = 10.0
THREADS_HELP = ("torch CPU threads (default: torch's choice); 1 is much faster on a machine busy with other "
                "jobs, where spinning OpenMP threads wait for cores")


def _rgb(ds: Dataset, name: str) -> np.ndarray:
    import cv2

    return cv2.cvtColor(ds.load_image(name), cv2.COLOR_BGR2RGB)


def _ids_with_pixels(ds: Dataset, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(label map, the instance ids of the json); a listed id without pixels fails in prepare_image."""
    labels = ds.load_mask(name)
    if labels is None:
        raise DatasetError(ds.root, [f"masks/{name}.png: missing (PreSIST-Vis needs the instance masks)"])
    return labels, np.array(sorted(ds.instances(name)), dtype=np.int64)


def load_training_images(datasets: Iterable[str | Path], priors: Iterable[str | Path], image_size: tuple[int, int],
                         patch: tuple[int, int], keep_labels: bool = False, progress: bool = True,
                         balance_priors: Iterable[str | Path] | None = None) -> list[Any]:
    """VisImages with targets: every image of each dataset with a line in its priors file.

    ``balance_priors`` (one per dataset): each mask's balance bin comes from that file's q25
    instead of its own label's (``VisImage.balance_key``); it must cover every labelled mask."""
    from tqdm import tqdm

    from presist.persistence.vis.data import prepare_image

    out = []
    datasets, priors = list(datasets), list(priors)
    if len(datasets) != len(priors):
        raise ValueError(f"need one priors file per dataset: {len(datasets)} datasets, {len(priors)} priors files "
                         "(--priors P1 P2 ... in the order of the datasets)")
    bal = list(balance_priors) if balance_priors is not None else [None] * len(datasets)
    if len(bal) != len(datasets):
        raise ValueError(f"need one balance priors file per dataset: {len(datasets)} datasets, {len(bal)} files "
                         "(--balance-priors B1 B2 ... in the order of the datasets)")
    for d, p, b in zip(datasets, priors, bal):
        ds = load(d)
        recs = read_priors(p, known=set(ds.mask_keys(None)))
        keys = None if b is None else {r.key: r.q25 for r in read_priors(b, known=set(ds.mask_keys(None)))}
        if keys is not None:
            lack = [r.key for r in recs if r.key not in keys]
            if lack:
                raise ValueError(f"{b}: no line for {len(lack)} of the masks {p} labels, e.g. {lack[0]}; the balance "
                                 "priors must cover every labelled mask (make it with --role all)")
        by_image: dict[str, list[PriorRecord]] = defaultdict(list)
        for r in recs:
            by_image[r.image].append(r)
        for name in tqdm(sorted(by_image), desc=f"load {ds.root.name}", unit="img", disable=not progress, leave=False):
            rs = sorted(by_image[name], key=lambda r: r.mask_id)
            labels = ds.load_mask(name)
            if labels is None:
                raise DatasetError(ds.root, [f"masks/{name}.png: missing but {p} has priors for it"])
            conf = np.array([np.nan if r.confidence is None else r.confidence for r in rs], dtype=np.float32)
            im = prepare_image(
                f"{ds.root.name}/{name}", _rgb(ds, name), labels, np.array([r.mask_id for r in rs]),
                image_size, patch, q25=np.array([r.q25 for r in rs]), q75=np.array([r.q75 for r in rs]),
                confidence=conf, keep_labels=keep_labels)
            if keys is not None:
                im.balance_key = np.log(np.array([keys[r.key] for r in rs], dtype=np.float64)).astype(np.float32)
            out.append(im)
    return out


def checkpoint_id(path: str | Path, weights_sha1: str | None = None) -> str:
    """The resume key of a priors file: the checkpoint's bytes and, with a pretrained backbone
    (whose frozen weights are not in the checkpoint), its weights file's SHA-1."""
    h = hashlib.sha1(Path(path).read_bytes()).hexdigest()
    if weights_sha1:
        h = hashlib.sha1(f"{h}:{weights_sha1}".encode()).hexdigest()
    return h[:16]


def dataset_sha1(ds: Dataset) -> str:
    """What identifies a dataset without reading its images: dataset.json, cameras.json and
    images.jsonl (names, times, poses, roles); a synthetic store is a function of its preset and
    seed, so this changes when the generator does."""
    h = hashlib.sha1()
    for name in ("dataset.json", "cameras.json", "images.jsonl"):
        f = ds.root / name
        h.update(name.encode() + b"\0" + (f.read_bytes() if f.exists() else b""))
    return h.hexdigest()[:16]


def store_entry(ds: Dataset, role: str) -> dict[str, Any]:
    """A model card's record of a dataset it saw (``role``: train, val or adapt)."""
    synth = ds.meta.get("generator") == "presist synth"
    return {"name": ds.name, "role": role, "preset": ds.meta.get("preset") if synth else None,
            "seed": ds.meta.get("seed") if synth else None, "sha1": dataset_sha1(ds), "path": str(ds.root.resolve())}


class TrainStoreError(ValueError):
    """Predicting a store the checkpoint was trained or validated on (its scores would flatter)."""


def seen_stores(doc: dict[str, Any], ds: Dataset) -> list[dict[str, Any]]:
    """The checkpoint's train / val stores that are ``ds``: the same SHA-1, the same synthetic
    preset and seed (a store regenerated by another generator version is still that store), or
    the same folder."""
    from presist.persistence.vis.card import stores_of

    me = store_entry(ds, "query")
    hits = []
    for st in stores_of(doc, ("train", "val")):
        same_synth = me["preset"] is not None and (st.get("preset"), st.get("seed")) == (me["preset"], me["seed"])
        if st.get("sha1") == me["sha1"] or same_synth or st.get("path") == me["path"]:
            hits.append(st)
    return hits


def store_masks(dataset: str | Path, role: str) -> tuple[Dataset, list[tuple[str, int]], list[str]]:
    """(the dataset, its (image, mask id) keys of the images with ``role``, those images in order)."""
    ds = load(dataset)
    keys = ds.mask_keys(None if role == "all" else role)
    if not keys:
        raise ValueError(f"no instance masks in the {role} images of {ds.root} (masks/<image>.png + masks/<image>.json)")
    return ds, keys, list(dict.fromkeys(k[0] for k in keys))


def resume_records(out: Path, keys: list[tuple[str, int]], cid: str,
                   log: Callable[[str], None] = print) -> list[PriorRecord]:
    """What ``out`` already holds from checkpoint ``cid`` for these masks (a resumed run keeps it)."""
    if not out.exists():
        return []
    try:
        old = read_priors(out, known=set(keys))
    except PriorsFileError:
        return []
    if old and all(r.source == "vis" and r.extra.get("checkpoint") == cid for r in old):
        return old
    if old:
        log(f"vis: {out} holds priors of another source or checkpoint; predicting all images again")
    return []


def resume_plan(out: Path, keys: list[tuple[str, int]], names: list[str], cid: str,
                log: Callable[[str], None] = print) -> tuple[list[PriorRecord], list[str]]:
    """(the records ``out`` keeps, the images still to predict), for the serial and the Ray path alike."""
    records = resume_records(out, keys, cid, log)
    done = {r.image for r in records}
    todo = [n for n in names if n not in done]
    if done:
        log(f"vis: {len(done)} images already in {out}, {len(todo)} to go")
    return records, todo


def check_store_and_key(doc: dict[str, Any], ds: Dataset, ckpt: Path, weights_sha1: str | None,
                        allow_train_store: bool, log: Callable[[str], None]) -> tuple[dict[str, Any], list[Any], dict[str, Any]]:
    """(card, seen stores, the priors lines' extra) of ``predict_dataset`` and ``vis_priors_ray``.

    Raises TrainStoreError for a store the checkpoint was trained or validated on (the shipped
    model, or any supervised on the generator's truth) unless ``allow_train_store``."""
    from presist.persistence.vis.card import card_of
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT

    card = card_of(doc)
    seen = seen_stores(doc, ds)
    if seen:
        what = ", ".join(f"{st.get('name') or st.get('path')} ({st.get('role', 'train')})" for st in seen)
        msg = (f"{ds.root} is a store checkpoint {ckpt} was trained on: {what}; its priors here score the "
               "model on its own training data")
        # Refused for the shipped model and any model supervised on the generator's truth (its
        # priors would be that truth, remembered); a model of pseudo-labels predicting its own
        # store (distilling a VLM for online use) is warned about only.
        strict = ckpt.resolve() == DEFAULT_CHECKPOINT.resolve() or card.get("supervision") == "generator truth"
        if strict and not allow_train_store:
            raise TrainStoreError(f"{msg}. Predict a store it never saw, pass --checkpoint with a model trained "
                                  "elsewhere, or --allow-train-store to predict it anyway (and say so)")
        log(f"vis: warning: {msg}" + (" (--allow-train-store)" if strict else ""))
    cid = checkpoint_id(ckpt, weights_sha1)
    # Per line, beside the checkpoint: what the model was supervised on (the map records it, the
    # report says it), and whether it was adapted to a map's evidence.
    extra = {"checkpoint": cid, "supervision": card.get("supervision", "other") + (" + map evidence" if card.get("adapted") else "")}
    return card, seen, extra


def predict_dataset(dataset: str | Path, out: str | Path, checkpoint: str | Path | None = None, role: str = "map",
                    weights: str | None = None, device: str | None = None, progress: bool = True,
                    log: Callable[[str], None] = print, allow_train_store: bool = False) -> dict[str, Any]:
    """Write ``out`` (priors.jsonl, source "vis") for every mask of the images with ``role``; resumes.

    A dataset the checkpoint was trained or validated on (its card's stores) is refused for the
    shipped checkpoint and any model supervised on the generator's truth unless
    ``allow_train_store`` (then predicted with a warning), and warned about for other models:
    priors on the training store flatter the model."""
    from tqdm import tqdm

    from presist.persistence.vis.default import DEFAULT_CHECKPOINT
    from presist.persistence.vis.infer import VisPredictor

    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    t0 = time.perf_counter()
    ds, keys, names = store_masks(dataset, role)
    pred = VisPredictor(ckpt, weights=weights, device=device)
    card, seen, extra = check_store_and_key(pred.doc, ds, ckpt, pred.weights_sha1, allow_train_store, log)
    cid = extra["checkpoint"]
    out = Path(out)
    records, todo = resume_plan(out, keys, names, cid, log)
    t_model = 0.0
    last_flush = time.perf_counter()
    for i, name in enumerate(tqdm(todo, desc="vis priors", unit="img", disable=not progress)):
        labels, ids = _ids_with_pixels(ds, name)
        ts = time.perf_counter()
        p = pred.predict(name, _rgb(ds, name), labels, ids)
        t_model += time.perf_counter() - ts
        records.extend(PriorRecord(name, int(m), float(a), float(b), "vis", float(c), extra)
                       for m, a, b, c in zip(p.mask_ids, p.q25, p.q75, p.confidence))
        if time.perf_counter() - last_flush > FLUSH_EVERY_S and i + 1 < len(todo):
            write_priors(out, records)  # atomic: an interrupted run resumes from here
            last_flush = time.perf_counter()
    order = {k: j for j, k in enumerate(keys)}
    records.sort(key=lambda r: order[r.key])
    out.parent.mkdir(parents=True, exist_ok=True)
    write_priors(out, records)
    return {"masks": len(records), "images": len(names), "predicted_images": len(todo), "model_s": t_model,
            "seconds": time.perf_counter() - t0, "checkpoint": str(ckpt), "device": str(pred.device),
            "card": card.get("summary", ""), "train_store": bool(seen)}


def spaced(items: list[Any], n: int | None) -> list[Any]:
    """At most ``n`` of ``items``, evenly spaced (all of them when n is None or larger)."""
    if n is None or n >= len(items):
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def train_on_datasets(datasets: list[str], priors: list[str], out: str | Path, model_cfg: dict[str, Any],
                      train_cfg: dict[str, Any], device: str | None = None, progress: bool = True,
                      log: Callable[[str], None] = print, val_datasets: list[str] | None = None,
                      val_priors: list[str] | None = None, val_max_images: int | None = None,
                      init: str | Path | None = None, balance_priors: list[str] | None = None,
                      val_balance_priors: list[str] | None = None):
    """Load the datasets' images and priors, then ``persistence.vis.train``.

    ``val_datasets`` (with ``val_priors``): validate on these stores (at most ``val_max_images``
    of their images, evenly spaced) instead of random frames of the training stores. ``init``:
    fine-tune that checkpoint (its card's labels and stores carry over into the new card).
    ``balance_priors`` / ``val_balance_priors``: the files whose q25 bins balance the masks
    (``load_training_images``)."""
    from presist.persistence.vis.card import model_card
    from presist.persistence.vis.checkpoint import file_sha1
    from presist.persistence.vis.model import VisConfig, VisModel
    from presist.persistence.vis.train import train

    cfg = VisConfig.from_any(model_cfg)
    # Patch size without building the model twice: timm's patch embed knows it.
    patch = VisModel(cfg).patch
    t0 = time.perf_counter()
    images = load_training_images(datasets, priors, cfg.image_size, patch, keep_labels=cfg.masked_only,
                                  progress=progress, balance_priors=balance_priors)
    val = None
    if val_datasets:
        if bool(balance_priors) != bool(val_balance_priors):
            raise ValueError("--balance-priors and --val-balance-priors go together (the validation loss is "
                             "balanced like the training's)")
        val = spaced(load_training_images(val_datasets, val_priors or [], cfg.image_size, patch,
                                          keep_labels=cfg.masked_only, progress=progress,
                                          balance_priors=val_balance_priors), val_max_images)
    elif len(datasets) > 1:
        log("vis train: validation on random frames of the training stores; near-duplicate frames of one walk "
            "make early stopping look better than it is on a new store (--val DATASET --val-priors P)")
    log(f"vis train: {len(images)} images, {sum(im.n_masks for im in images)} masks loaded in "
        f"{time.perf_counter() - t0:.1f} s" + (f"; validation: {len(val)} images of {', '.join(map(str, val_datasets))}"
                                               if val is not None else ""))
    all_priors = [*priors, *(val_priors or [])]
    prov = {"datasets": [str(Path(d).resolve()) for d in datasets], "priors": [str(Path(p).resolve()) for p in priors],
            "priors_sources": sorted({r.source for p in priors for r in read_priors(p)}),
            "val_datasets": [str(Path(d).resolve()) for d in val_datasets or []],
            "val_priors": [str(Path(p).resolve()) for p in val_priors or []],
            "balance_priors": [str(Path(p).resolve()) for p in balance_priors or []]}
    stores = [store_entry(load(d), "train") for d in datasets] + [store_entry(load(d), "val") for d in val_datasets or []]
    wsha = file_sha1(cfg.weights) if cfg.pretrained and cfg.weights else None
    sources = {r.source for p in all_priors for r in read_priors(p)}
    extra: dict[str, Any] = {}
    if init is not None:
        from presist.persistence.vis.card import card_of
        from presist.persistence.vis.checkpoint import load_checkpoint

        init_card = card_of(load_checkpoint(init))
        sources |= set(init_card.get("labels", {}))
        # A store of the init's card that is one of these (same hash, or the same folder name when
        # the init's card predates hashes) is listed once, with this training's role.
        known = {st["sha1"] for st in stores} | {Path(st["path"]).name for st in stores}
        stores += [st for st in init_card.get("stores", [])
                   if st.get("sha1") not in known and Path(str(st.get("path") or "")).name not in known]
        extra["fine_tuned_from"] = {"checkpoint": str(Path(init).resolve()), "id": checkpoint_id(init),
                                    "summary": init_card.get("summary")}
    card = model_card(sources, stores, wsha, **extra)
    log(f"vis train: model card: {card['summary']}")
    return train(images, out, cfg, train_cfg, device=device, progress=progress, log=log, provenance=prov,
                 val_images=val, card=card, init=init)


# ------------------------------------------------------------------------------------ Ray

RAY_FLUSH_EVERY_S = 10.0


class VisActor:
    """One model per actor (Ray Data's ``map_batches`` callable class): image names in, one row per mask out."""

    def __init__(self, dataset: str, checkpoint: str, weights: str | None, device: str | None, threads: int,
                 checkpoint_id: str):
        import torch

        from presist.persistence.vis.infer import VisPredictor

        torch.set_num_threads(max(1, threads))
        self.ds = load(dataset)
        self.pred = VisPredictor(checkpoint, weights=weights, device=device)
        self.cid = checkpoint_id

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, Any]:
        cols: dict[str, list[Any]] = {k: [] for k in ("image", "mask_id", "q25", "q75", "confidence", "model_s")}
        for name in (str(n) for n in batch["image"]):
            labels, ids = _ids_with_pixels(self.ds, name)
            t0 = time.perf_counter()
            p = self.pred.predict(name, _rgb(self.ds, name), labels, ids)
            dt = time.perf_counter() - t0
            n = len(p.mask_ids)
            cols["image"] += [name] * n
            cols["mask_id"] += [int(m) for m in p.mask_ids]
            cols["q25"] += [float(v) for v in p.q25]
            cols["q75"] += [float(v) for v in p.q75]
            cols["confidence"] += [float(v) for v in p.confidence]
            cols["model_s"] += [dt / max(n, 1)] * n
        return {k: np.asarray(v) for k, v in cols.items()}


def vis_priors_ray(dataset: str | Path, out: str | Path, address: str, checkpoint: str | Path | None = None,
                   role: str = "map", weights: str | None = None, device: str | None = None,
                   threads: int | None = None, workers: int | None = None, batch_images: int = 4,
                   flush_every_s: float = RAY_FLUSH_EVERY_S, progress: bool = True,
                   log: Callable[[str], None] = print, allow_train_store: bool = False) -> dict[str, Any]:
    """:func:`presist.mapping.priors_vis.predict_dataset` on a Ray cluster (same file, same resume)."""
    import ray

    from presist.mapping.priors_ray import Collector
    from presist.mapping.ray_cluster import connect
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT

    t0 = time.perf_counter()
    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    ds, keys, names = store_masks(dataset, role)
    from presist.persistence.vis.checkpoint import file_sha1, load_checkpoint

    doc = load_checkpoint(ckpt)
    cfg = doc.get("config") or {}
    wfile = weights or cfg.get("weights")
    wsha = file_sha1(wfile) if cfg.get("pretrained") and wfile and Path(wfile).is_file() else None
    _, _, extra = check_store_and_key(doc, ds, ckpt, wsha, allow_train_store, log)
    cid = extra["checkpoint"]
    out = Path(out)
    records, todo = resume_plan(out, keys, names, cid, log)
    order = {k: j for j, k in enumerate(keys)}
    col = Collector(out, records, order, flush_every_s)
    info = connect(address, log=log if progress else None)
    threads = max(1, threads or 1)
    use_gpu = info.gpus > 0 and device != "cpu"
    n_act = workers or (int(info.gpus) if use_gpu else max(1, int(info.cpus) // threads))
    n_act = max(1, min(n_act, len(todo) or 1))
    t_model = 0.0
    if todo:
        from ray.data import DataContext

        import logging

        ctx = DataContext.get_current()
        ctx.enable_progress_bars = bool(progress)
        ctx.verbose_progress = False
        logging.getLogger("ray.data").setLevel(logging.WARNING)  # its per-operator INFO lines, not ours
        items = ray.data.from_items([{"image": n} for n in todo], override_num_blocks=max(1, len(todo) // max(batch_images, 1)))
        # ``num_cpus``: the actor's torch threads; one GPU per actor when there are GPUs.
        res = items.map_batches(
            VisActor, batch_size=max(1, batch_images), compute=ray.data.ActorPoolStrategy(size=n_act),
            fn_constructor_kwargs={"dataset": str(ds.root), "checkpoint": str(ckpt), "weights": weights,
                                   "device": device if not use_gpu else (device or "cuda"), "threads": threads,
                                   "checkpoint_id": cid},
            num_cpus=threads, num_gpus=1 if use_gpu else 0)  # Ray Data restarts a dead actor, reruns its batch
        for b in res.iter_batches(batch_size=None, batch_format="numpy"):
            per: dict[str, list[PriorRecord]] = {}
            for name, m, a, q, c, s in zip(b["image"], b["mask_id"], b["q25"], b["q75"], b["confidence"],
                                           b["model_s"]):
                per.setdefault(str(name), []).append(
                    PriorRecord(str(name), int(m), float(a), float(q), "vis", float(c), dict(extra)))
                t_model += float(s)
            for name, recs in per.items():
                col.add(name, recs)
    col.flush()
    missing = [n for n in names if n not in col.by_image]
    if missing:
        raise RuntimeError(f"vis --ray: {len(missing)} image(s) came back without priors, first {missing[0]}")
    return {"masks": sum(len(v) for v in col.by_image.values()), "images": len(names), "predicted_images": len(todo),
            "model_s": t_model, "seconds": time.perf_counter() - t0, "checkpoint": str(ckpt),
            "device": ("cuda" if use_gpu else "cpu") + f" x{n_act} Ray actors", "duplicates": col.duplicates}


# ------------------------------------------------------------------------------------ CLI


def _size(text: str) -> tuple[int, int]:
    parts = text.lower().replace("x", ",").split(",")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HEIGHT,WIDTH (e.g. 476,644), got {text!r}") from None
    return h, w


def _add_priors_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="CKPT",
                   help="a model from `presist vis train` (default: the shipped offline model, "
                        "persistence/data/vis_default.pt)")
    p.add_argument("--weights", metavar="PATH",
                   help="backbone weights file, when the checkpoint's pretrained backbone file moved")
    p.add_argument("--role", choices=ROLES, default="map", help="masks of which images (default: map)")
    p.add_argument("--device", help="torch device (default: cuda when present, else cpu)")
    p.add_argument("--threads", type=int, metavar="N", help=THREADS_HELP)
    p.add_argument("--allow-train-store", action="store_true",
                   help="predict a store the checkpoint was trained or validated on (refused otherwise: its "
                        "priors there flatter the model); a warning says so")
    from presist.mapping.priors_ray import add_ray_arguments  # no ray import: only the options

    add_ray_arguments(p, "vis")


def _add_train_arguments(t: argparse.ArgumentParser) -> None:
    from presist.persistence.vis.train import PAPER

    t.add_argument("datasets", nargs="+", metavar="DATASET", help="presist dataset folders")
    t.add_argument("--priors", nargs="+", required=True, metavar="P",
                   help="one priors.jsonl per dataset, same order (Lang pseudo-labels; oracle on synthetic stores)")
    t.add_argument("--out", required=True, metavar="CKPT", help="checkpoint to write; CKPT.train-state makes a rerun resume")
    t.add_argument("--init", metavar="CKPT",
                   help="fine-tune this checkpoint (same model config; its weights and target statistics) instead "
                        "of starting from random weights")
    t.add_argument("--val", nargs="+", metavar="DATASET",
                   help="validate on these stores (never trained on) instead of random frames of the training "
                        "stores, whose near-duplicate frames flatter early stopping")
    t.add_argument("--val-priors", nargs="+", metavar="P", help="one priors.jsonl per --val dataset, same order")
    t.add_argument("--balance-priors", nargs="+", metavar="B",
                   help="one priors.jsonl per dataset whose q25 bins balance the masks instead of their own labels' "
                        "(with remaining-life labels: the oracle-context priors, one bin per context)")
    t.add_argument("--val-balance-priors", nargs="+", metavar="B", help="the same for the --val datasets")
    t.add_argument("--val-max-images", type=int, metavar="N",
                   help="validate on at most N images of the --val stores, evenly spaced (default: all)")
    t.add_argument("--device", help="torch device (default: cuda when present, else cpu)")
    t.add_argument("--threads", type=int, metavar="N", help=THREADS_HELP)
    m = t.add_argument_group("model (defaults: DINOv2 ViT-L + LoRA; --offline: the small CPU model)")
    m.add_argument("--offline", action="store_true",
                   help="start from the offline default (small random-init ViT, trained end to end); flags override it")
    m.add_argument("--backbone", help="timm model name (default vit_large_patch14_dinov2.lvd142m)")
    m.add_argument("--weights", metavar="PATH", help="local backbone weights (timm file or Meta's raw dinov2_*.pth)")
    m.add_argument("--no-pretrained", action="store_true", help="ablation: random-init backbone")
    m.add_argument("--image-size", type=_size, metavar="H,W", help="model input size, multiples of the patch")
    m.add_argument("--adapters", choices=("lora", "none", "full"),
                   help="lora (default) | none = frozen backbone, no adapters (ablation) | full fine-tuning")
    m.add_argument("--lora-rank", type=int, help="rank of the LoRA adapters on the backbone's attention (--adapters lora)")
    m.add_argument("--masked-only", action="store_true", help="ablation: the backbone sees only the masked region")
    m.add_argument("--dense", action="store_true", help="ablation: per-patch head, pooled under the mask")
    m.add_argument("--mask-geometry", action=argparse.BooleanOptionalAction, default=None,
                   help="add the mask's size and place (patch grid) to its object query (the offline model's default)")
    m.add_argument("--context-crop", type=int, metavar="PX",
                   help="not in the paper: add a PX-pixel crop around each mask's box, encoded by the same backbone, "
                        "to its object query (0 = off, the default)")
    m.add_argument("--context-margin", type=float, metavar="F", help="context crop side = F x the box's longer side (2.5)")
    m.add_argument("--surround", type=int, metavar="N",
                   help="not in the paper: add the pooled tokens of a ring of N patch cells around each mask to its "
                        "object query (0 = off, the default; --offline: 1)")
    o = t.add_argument_group(f"optimisation (CPU-sized defaults; --paper: {PAPER})")
    o.add_argument("--paper", action="store_true", help="the paper's lr, batch, instances/epoch, epochs, patience")
    o.add_argument("--lr", type=float, help="AdamW learning rate")
    o.add_argument("--batch-size", type=int, help="masks per step")
    o.add_argument("--masks-per-image", type=int, help="masks drawn from each training image per step")
    o.add_argument("--instances-per-epoch", type=int, help="masks seen per epoch")
    o.add_argument("--epochs", type=int, help="maximum number of epochs (--patience may stop earlier)")
    o.add_argument("--patience", type=int, help="epochs without validation gain before stopping")
    o.add_argument("--val-fraction", type=float, help="share of images held out at random when no --val is given "
                                                       "(default 0.15)")
    o.add_argument("--select", choices=("loss", "median", "last"),
                   help="the epoch kept: loss (default) = lowest validation loss (balanced like the training); "
                        "median = lowest median |log q25 error| of the validation masks; last = the last epoch")
    o.add_argument("--balance", type=float, metavar="B",
                   help="weigh a mask count(its log-q25 bin)^-B: 0 off (default), 1 every bin the same (--offline: 0.75)")
    o.add_argument("--lr-schedule", choices=("constant", "cosine"), help="constant (default) | cosine decay over the epochs")
    o.add_argument("--confidence-target", choices=("error", "label"),
                   help="error (default): 1 when the prediction is within δ of the label; label: the teacher's confidence")
    o.add_argument("--color-jitter", type=float, metavar="S",
                   help="photometric augmentation: log-normal brightness, contrast, saturation and channel gains "
                        "of sigma S (0 = off, the default; --offline: 0.3)")
    o.add_argument("--channel-shuffle", type=float, metavar="P",
                   help="permute a training image's colour channels with probability P (0 = off, the default; --offline: 0.5)")
    o.add_argument("--seed", type=int, help="seed of the initialisation, sampling and augmentation (a run is repeatable)")
    o.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")


def add_arguments(parser: argparse.ArgumentParser, source: str | None = None) -> Any:
    """``source="vis"``: the options of ``presist priors vis``; None: the ``presist vis`` command
    (returns its sub-parsers, to which ``presist.reloc.vis_cli`` adds ``adapt``)."""
    if source == "vis":
        _add_priors_arguments(parser)
        return None
    sub = parser.add_subparsers(dest="vis_command", metavar="ACTION", required=True)
    t = sub.add_parser("train", help="train PreSIST-Vis on datasets + priors files -> checkpoint")
    _add_train_arguments(t)
    c = sub.add_parser("card", help="print a checkpoint's model card: what it was supervised on, its stores, "
                                    "the training's kept epoch")
    c.add_argument("checkpoint", nargs="?", metavar="CKPT", help="default: the shipped offline model")
    c.add_argument("--json", action="store_true", help="the card and the training summary as JSON")
    pr = sub.add_parser("predict", help="the same as `presist priors vis`")
    pr.add_argument("dataset", metavar="DATASET", help="presist dataset folder")
    pr.add_argument("--out", required=True, metavar="PRIORS_JSONL", help="where to write priors.jsonl")
    _add_priors_arguments(pr)
    return sub


def _train_configs(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    from presist.persistence.vis.default import OFFLINE_MODEL, OFFLINE_TRAIN
    from presist.persistence.vis.train import PAPER

    mcfg: dict[str, Any] = dict(OFFLINE_MODEL) if args.offline else {}
    tcfg: dict[str, Any] = dict(OFFLINE_TRAIN) if args.offline else {}
    if args.paper:
        tcfg.update(PAPER)
    for flag, key in (("backbone", "backbone"), ("weights", "weights"), ("image_size", "image_size"),
                      ("adapters", "adapters"), ("lora_rank", "lora_rank"), ("context_crop", "context_crop"),
                      ("context_margin", "context_margin"), ("surround", "surround")):
        if getattr(args, flag) is not None:
            mcfg[key] = getattr(args, flag)
    if args.weights is not None:
        mcfg["pretrained"] = True
    if args.no_pretrained:
        mcfg["pretrained"], mcfg["weights"] = False, None
    if args.masked_only:
        mcfg["masked_only"] = True
    if args.dense:
        mcfg["dense"] = True
    if args.mask_geometry is not None:
        mcfg["mask_geometry"] = args.mask_geometry
    for key in ("lr", "batch_size", "masks_per_image", "instances_per_epoch", "epochs", "patience", "val_fraction",
                "balance", "lr_schedule", "confidence_target", "color_jitter", "channel_shuffle", "seed", "select"):
        if getattr(args, key) is not None:
            tcfg[key] = getattr(args, key)
    return mcfg, tcfg


def run(args: argparse.Namespace) -> int:
    from presist.persistence.vis.model import VisError

    action = getattr(args, "vis_command", None)
    if getattr(args, "ray", None) and action != "train":
        return _run_ray(args, prog="presist priors vis" if action is None else "presist vis predict")
    if getattr(args, "threads", None):
        import torch

        # Restored afterwards: `presist demo` runs this in its own process.
        before = torch.get_num_threads()
        torch.set_num_threads(args.threads)
        try:
            args.threads = None
            return run(args)
        finally:
            torch.set_num_threads(before)
    prog = "presist vis train" if action == "train" else "presist priors vis" if action is None else f"presist vis {action}"
    try:
        if action == "card":
            doc = model_summary(args.checkpoint)
            if args.json:
                print(json.dumps(doc, indent=2))
            else:
                print(f"{doc['checkpoint']}: {doc['card'].get('summary', '')}")
                t = doc.get("training") or {}
                start = "the initial model" if t.get("init") else "the training mean"
                for key, what in (("epoch_0", f"epoch 0 ({start})"), ("kept", "kept epoch")):
                    if key in t:
                        r = t[key]
                        print(f"  {what} {r.get('epoch') if key == 'kept' else ''}: val loss {r.get('val_loss', float('nan')):.4f}, "
                              f"median |log q25 err| {r.get('val_median_abs_log_q25', float('nan')):.3f}".replace(" :", ":"))
                if t:
                    print(f"  validation: {t.get('val_split')}, kept by {t.get('select')}")
            return 0
        if action == "train":
            mcfg, tcfg = _train_configs(args)
            if bool(args.val) != bool(args.val_priors) or (args.val and len(args.val) != len(args.val_priors)):
                raise ValueError("--val and --val-priors go together, one priors file per validation dataset "
                                 f"(got {len(args.val or [])} datasets, {len(args.val_priors or [])} priors files)")
            res = train_on_datasets(args.datasets, args.priors, args.out, mcfg, tcfg, device=args.device,
                                    progress=not args.no_progress, val_datasets=args.val, val_priors=args.val_priors,
                                    val_max_images=args.val_max_images, init=args.init,
                                    balance_priors=args.balance_priors, val_balance_priors=args.val_balance_priors)
            best = res.history[res.best_epoch] if res.history else {}
            print(f"{prog}: {res.path}: kept epoch {res.best_epoch}/{res.epochs_run} "
                  f"(val loss {best.get('val_loss', float('nan')):.4f}, median |log q25 err| "
                  f"{best.get('val_median_abs_log_q25', float('nan')):.3f}); {res.seconds:.1f} s")
            return 0
        info = predict_dataset(args.dataset, args.out, args.checkpoint, args.role, args.weights, args.device,
                               allow_train_store=args.allow_train_store)
    except (VisError, DatasetError, PriorsFileError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    n_img = max(info["predicted_images"], 1)
    print(f"{prog}: {info['masks']} masks of {info['images']} {args.role} images → {args.out} "
          f"(checkpoint {info['checkpoint']}, {info['device']}; {info['predicted_images']} images predicted, "
          f"{1000 * info['model_s'] / n_img:.0f} ms per image; predictor time {info['seconds']:.2f} s)")
    print(f"{prog}: model: {info['card']}" + ("  [WARNING: a store it was trained on]" if info["train_store"] else ""))
    return 0


def model_summary(checkpoint: str | Path | None = None) -> dict[str, Any]:
    """A checkpoint's card and its training's epoch 0 / kept epoch (``presist vis card``)."""
    from presist.persistence.vis.card import card_of
    from presist.persistence.vis.checkpoint import load_checkpoint
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT

    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    doc = load_checkpoint(ckpt)
    t = doc.get("train") or {}
    hist = t.get("history") or []
    training: dict[str, Any] = {}
    if hist:
        kept = int(t.get("best_epoch", len(hist) - 1))
        training = {"epoch_0": hist[0], "kept": hist[min(kept, len(hist) - 1)], "epochs_run": t.get("epochs_run"),
                    # Checkpoints before 0.2.0 held out random frames and kept the lowest loss.
                    "val_split": t.get("val_split", "frames"), "select": t.get("select", "loss"),
                    "n_train_images": t.get("n_train_images"), "n_val_images": t.get("n_val_images"),
                    "init": t.get("init")}
    out = {"checkpoint": str(ckpt), "id": checkpoint_id(ckpt), "card": card_of(doc), "training": training,
           "train_config": doc.get("train_config"), "config": doc.get("config")}
    if doc.get("adapt"):
        a = doc["adapt"]
        out["adapt"] = {k: a.get(k) for k in ("epochs_run", "best_epoch", "best_val", "masks_bounded", "base_sha1")}
    return out


def _run_ray(args: argparse.Namespace, prog: str) -> int:
    from presist.mapping.ray_cluster import RayUnavailableError
    from presist.persistence.vis.model import VisError

    try:
        info = vis_priors_ray(args.dataset, args.out, args.ray, args.checkpoint, args.role, args.weights, args.device,
                              threads=args.threads, workers=args.ray_workers, batch_images=args.ray_batch,
                              allow_train_store=getattr(args, "allow_train_store", False))
    except (VisError, DatasetError, PriorsFileError, ValueError, RayUnavailableError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    n_img = max(info["predicted_images"], 1)
    print(f"{prog}: {info['masks']} masks of {info['images']} {args.role} images → {args.out} "
          f"(checkpoint {info['checkpoint']}, {info['device']}; {info['predicted_images']} images predicted, "
          f"{1000 * info['model_s'] / n_img:.0f} ms per image in the actors; {info['seconds']:.2f} s)")
    return 0


def offline_training_data(seeds: Iterable[int], work: str | Path, label: str = "oracle",
                          log: Callable[[str], None] = print) -> tuple[list[str], list[str]]:
    """(datasets, priors files) the offline model trains on: a default-preset store per seed in
    ``work`` and its ``label`` priors of all images (made once, reused by a rerun).

    ``label``: ``oracle`` (the default since 0.2.0): the true remaining life at each image's
    time, the quantity the paper predicts and ``presist eval`` scores. An image shows an object's
    context, not its age: the age-dependent part of the remaining life is noise around a
    conditional median, which the regression learns. ``oracle-context`` (each context's lifetime
    counted from placement, the 0.1.0 model's labels) overstates the life left of objects whose
    lifetimes age (Weibull k > 1): seen at a random moment, they have less left than a fresh one.
    Any other ``presist priors`` source runs the same way (``table``: a class-only teacher).
    Both are the synthetic generator's truth: a model trained on them is not zero-shot.
    """
    from presist.mapping import priors as priors_cli
    from presist.mapping.synth import generate

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    datasets, priors = [], []
    for s in seeds:
        d, p = work / f"store_s{s}", work / f"store_s{s}.{label}.jsonl"
        if not (d / "dataset.json").exists():
            log(f"vis: synthetic store of seed {s} -> {d}")
            generate(d, preset="default", seed=s)
        if not p.exists() and priors_cli.main([label, str(d), "--role", "all", "--out", str(p)]) != 0:
            raise ValueError(f"presist priors {label} {d} failed")
        datasets.append(str(d))
        priors.append(str(p))
    return datasets, priors


def train_offline(work: str | Path, out: str | Path, seeds: Iterable[int] | None = None,
                  val_seeds: Iterable[int] | None = None, label: str | None = None, init: str | Path | None = None,
                  from_scratch: bool = False, train_seed: int | None = None, balance_label: str | None = "",
                  stages: int | None = None, log: Callable[[str], None] = print):
    """The shipped offline model's recipe (``persistence.vis.default``) on stores of ``seeds``
    (default TRAIN_SEEDS), validated on ``val_seeds`` (VAL_SEEDS), made in ``work``:

    1. stage 1, the 0.1.0 model: OFFLINE_TRAIN on PRETRAIN_LABEL priors, random validation frames
       (into ``work/stage1.pt``; skipped when ``init`` names it);
    2. OFFLINE_FINETUNE from it on ``label`` (OFFLINE_LABEL) priors, validated on the val stores.

    Stage 2's masks are balanced by the bins of ``balance_label`` priors (default
    OFFLINE_BALANCE_LABEL; None: by their own labels). ``from_scratch``: one stage, OFFLINE_TRAIN
    on ``label`` from random weights. ``stages`` (default SHIPPED_STAGES, what the shipped
    checkpoint went through): 1 trains stage 1 into ``out`` and stops. Returns the TrainResult of
    the last stage."""
    from presist.persistence.vis.default import (
        OFFLINE_BALANCE_LABEL,
        OFFLINE_FINETUNE,
        OFFLINE_LABEL,
        OFFLINE_MODEL,
        OFFLINE_TRAIN,
        OFFLINE_VAL_IMAGES,
        PRETRAIN_LABEL,
        SHIPPED_STAGES,
        TRAIN_SEEDS,
        VAL_SEEDS,
    )

    stages = SHIPPED_STAGES if stages is None else stages
    if stages not in (1, 2):
        raise ValueError(f"stages: 1 or 2, not {stages}")
    if stages == 1 and init is not None:
        raise ValueError("init names stage 1's checkpoint: it needs stages=2")
    if stages == 1 and not from_scratch:
        d1, p1 = offline_training_data(TRAIN_SEEDS if seeds is None else seeds, work, PRETRAIN_LABEL, log=log)
        tcfg1 = dict(OFFLINE_TRAIN, **({} if train_seed is None else {"seed": train_seed}))
        log(f"vis: stage 1 only ({PRETRAIN_LABEL} labels, random validation frames: the shipped model's recipe) -> {out}")
        return train_on_datasets(d1, p1, out, OFFLINE_MODEL, tcfg1, log=log)
    if balance_label == "":
        balance_label = OFFLINE_BALANCE_LABEL
    seeds = list(TRAIN_SEEDS if seeds is None else seeds)
    val_seeds = list(VAL_SEEDS if val_seeds is None else val_seeds)
    label = label or OFFLINE_LABEL
    datasets, priors = offline_training_data(seeds, work, label, log=log)
    val_d, val_p = offline_training_data(val_seeds, work, label, log=log)
    if not from_scratch and init is None:
        init = Path(work) / "stage1.pt"
        d1, p1 = offline_training_data(seeds, work, PRETRAIN_LABEL, log=log)
        log(f"vis: stage 1 ({PRETRAIN_LABEL} labels, random validation frames) -> {init}")
        train_on_datasets(d1, p1, init, OFFLINE_MODEL, OFFLINE_TRAIN, log=log)
    tcfg = dict(OFFLINE_TRAIN if from_scratch else OFFLINE_FINETUNE)
    if train_seed is not None:
        tcfg["seed"] = train_seed
    bal = val_bal = None
    if balance_label and balance_label != label:
        bal = offline_training_data(seeds, work, balance_label, log=log)[1]
        val_bal = offline_training_data(val_seeds, work, balance_label, log=log)[1]
    return train_on_datasets(datasets, priors, out, OFFLINE_MODEL, tcfg, log=log, val_datasets=val_d, val_priors=val_p,
                             val_max_images=OFFLINE_VAL_IMAGES, init=None if from_scratch else init,
                             balance_priors=bal, val_balance_priors=val_bal)


def write_offline_card(ckpt: str | Path, work: str | Path, seeds: Iterable[int] | None = None,
                       log: Callable[[str], None] = print) -> dict[str, Any]:
    """Write the model card of a stage-1 offline checkpoint (the 0.1.0 model, made before cards)
    into ``ckpt``: PRETRAIN_LABEL labels on the stores of ``seeds`` (TRAIN_SEEDS; made in
    ``work`` if missing, their hashes recorded), validated on random frames of them. The weights
    and everything else in the file stay as they are. Returns the card."""
    import io

    import torch

    from presist.persistence.atomic import atomic_write_bytes
    from presist.persistence.vis.card import model_card
    from presist.persistence.vis.checkpoint import load_checkpoint
    from presist.persistence.vis.default import PRETRAIN_LABEL, TRAIN_SEEDS

    doc = load_checkpoint(ckpt)
    datasets, _ = offline_training_data(TRAIN_SEEDS if seeds is None else seeds, work, PRETRAIN_LABEL, log=log)
    card = model_card([PRETRAIN_LABEL], [store_entry(load(d), "train") for d in datasets],
                      validation="random frames of the training stores (0.1.0)")
    for st in card["stores"]:
        st["path"] = None  # where it was made here, not where it was trained
    doc["card"] = card
    buf = io.BytesIO()
    torch.save(doc, buf)
    atomic_write_bytes(ckpt, buf.getvalue())
    log(f"vis: card written into {ckpt}: {card['summary']}")
    return card


def demo_checkpoint(seed: int, work: str | Path, log: Callable[[str], None] = print) -> Path:
    """The checkpoint ``presist demo`` uses for a store of ``seed``: the shipped one, unless it was
    trained or validated on that very seed (then one is trained in ``work`` with the shipped
    recipe on as many other seeds: hours of CPU, see ``persistence.vis.default``), or the file is
    missing."""
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT, TRAIN_SEEDS, VAL_SEEDS

    seen = (*TRAIN_SEEDS, *VAL_SEEDS)
    if seed not in seen and DEFAULT_CHECKPOINT.exists():
        return DEFAULT_CHECKPOINT
    others = [s for s in range(seed + 1, seed + 100) if s != seed][:len(seen)]
    seeds, val_seeds = others[:len(TRAIN_SEEDS)], others[len(TRAIN_SEEDS):]
    why = "it was trained or validated on this seed" if seed in seen else f"{DEFAULT_CHECKPOINT} is missing"
    log(f"vis: training a checkpoint on stores of seeds {seeds}, validated on {val_seeds} ({why})")
    out = Path(work) / "vis.pt"
    train_offline(work, out, seeds, val_seeds, log=log)
    return out


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "vis", argv)


if __name__ == "__main__":
    sys.exit(main())
