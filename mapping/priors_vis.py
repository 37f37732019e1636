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
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from presist.mapping.dataset import Dataset, DatasetError, load
from presist.persistence.priors_file import PriorRecord, PriorsFileError, read_priors, write_priors

__all__ = ["add_arguments", "demo_checkpoint", "load_training_images", "offline_training_data", "predict_dataset", "run",
           "train_on_datasets"]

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
                         patch: tuple[int, int], keep_labels: bool = False, progress: bool = True) -> list[Any]:
    """VisImages with targets: every image of each dataset with a line in its priors file."""
    from tqdm import tqdm

    from presist.persistence.vis.data import prepare_image

    out = []
    datasets, priors = list(datasets), list(priors)
    if len(datasets) != len(priors):
        raise ValueError(f"need one priors file per dataset: {len(datasets)} datasets, {len(priors)} priors files "
                         "(--priors P1 P2 ... in the order of the datasets)")
    for d, p in zip(datasets, priors):
        ds = load(d)
        recs = read_priors(p, known=set(ds.mask_keys(None)))
        by_image: dict[str, list[PriorRecord]] = defaultdict(list)
        for r in recs:
            by_image[r.image].append(r)
        for name in tqdm(sorted(by_image), desc=f"load {ds.root.name}", unit="img", disable=not progress, leave=False):
            rs = sorted(by_image[name], key=lambda r: r.mask_id)
            labels = ds.load_mask(name)
            if labels is None:
                raise DatasetError(ds.root, [f"masks/{name}.png: missing but {p} has priors for it"])
            conf = np.array([np.nan if r.confidence is None else r.confidence for r in rs], dtype=np.float32)
            out.append(prepare_image(
                f"{ds.root.name}/{name}", _rgb(ds, name), labels, np.array([r.mask_id for r in rs]),
                image_size, patch, q25=np.array([r.q25 for r in rs]), q75=np.array([r.q75 for r in rs]),
                confidence=conf, keep_labels=keep_labels))
    return out


def checkpoint_id(path: str | Path) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()[:16]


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


def predict_dataset(dataset: str | Path, out: str | Path, checkpoint: str | Path | None = None, role: str = "map",
                    weights: str | None = None, device: str | None = None, progress: bool = True,
                    log: Callable[[str], None] = print) -> dict[str, Any]:
    """Write ``out`` (priors.jsonl, source "vis") for every mask of the images with ``role``; resumes."""
    from tqdm import tqdm

    from presist.persistence.vis.default import DEFAULT_CHECKPOINT
    from presist.persistence.vis.infer import VisPredictor

    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    t0 = time.perf_counter()
    ds = load(dataset)
    keys = ds.mask_keys(None if role == "all" else role)
    if not keys:
        raise ValueError(f"no instance masks in the {role} images of {ds.root} (masks/<image>.png + masks/<image>.json)")
    names = list(dict.fromkeys(k[0] for k in keys))
    pred = VisPredictor(ckpt, weights=weights, device=device)
    cid = checkpoint_id(ckpt)
    out = Path(out)
    records = resume_records(out, keys, cid, log)
    done = {r.image for r in records}
    todo = [n for n in names if n not in done]
    if done:
        log(f"vis: {len(done)} images already in {out}, {len(todo)} to go")
    t_model = 0.0
    last_flush = time.perf_counter()
    for i, name in enumerate(tqdm(todo, desc="vis priors", unit="img", disable=not progress)):
        labels, ids = _ids_with_pixels(ds, name)
        ts = time.perf_counter()
        p = pred.predict(name, _rgb(ds, name), labels, ids)
        t_model += time.perf_counter() - ts
        records.extend(PriorRecord(name, int(m), float(a), float(b), "vis", float(c), {"checkpoint": cid})
                       for m, a, b, c in zip(p.mask_ids, p.q25, p.q75, p.confidence))
        if time.perf_counter() - last_flush > FLUSH_EVERY_S and i + 1 < len(todo):
            write_priors(out, records)  # atomic: an interrupted run resumes from here
            last_flush = time.perf_counter()
    order = {k: j for j, k in enumerate(keys)}
    records.sort(key=lambda r: order[r.key])
    out.parent.mkdir(parents=True, exist_ok=True)
    write_priors(out, records)
    return {"masks": len(records), "images": len(names), "predicted_images": len(todo), "model_s": t_model,
            "seconds": time.perf_counter() - t0, "checkpoint": str(ckpt), "device": str(pred.device)}


def train_on_datasets(datasets: list[str], priors: list[str], out: str | Path, model_cfg: dict[str, Any],
                      train_cfg: dict[str, Any], device: str | None = None, progress: bool = True,
                      log: Callable[[str], None] = print):
    """Load the datasets' images and priors, then ``persistence.vis.train``."""
    from presist.persistence.vis.model import VisConfig, VisModel
    from presist.persistence.vis.train import train

    cfg = VisConfig.from_any(model_cfg)
    # Patch size without building the model twice: timm's patch embed knows it.
    patch = VisModel(cfg).patch
    t0 = time.perf_counter()
    images = load_training_images(datasets, priors, cfg.image_size, patch, keep_labels=cfg.masked_only,
                                  progress=progress)
    log(f"vis train: {len(images)} images, {sum(im.n_masks for im in images)} masks loaded in "
        f"{time.perf_counter() - t0:.1f} s")
    prov = {"datasets": [str(Path(d).resolve()) for d in datasets], "priors": [str(Path(p).resolve()) for p in priors],
            "priors_sources": sorted({r.source for p in priors for r in read_priors(p)})}
    return train(images, out, cfg, train_cfg, device=device, progress=progress, log=log, provenance=prov)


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
                   log: Callable[[str], None] = print) -> dict[str, Any]:
    """:func:`presist.mapping.priors_vis.predict_dataset` on a Ray cluster (same file, same resume)."""
    import ray

    from presist.mapping.priors_ray import Collector
    from presist.mapping.ray_cluster import connect
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT

    t0 = time.perf_counter()
    ckpt = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    ds = load(dataset)
    keys = ds.mask_keys(None if role == "all" else role)
    if not keys:
        raise ValueError(f"no instance masks in the {role} images of {ds.root} (masks/<image>.png + masks/<image>.json)")
    names = list(dict.fromkeys(k[0] for k in keys))
    cid = checkpoint_id(ckpt)
    out = Path(out)
    records = resume_records(out, keys, cid, log)
    done = {r.image for r in records}
    todo = [n for n in names if n not in done]
    if done:
        log(f"vis: {len(done)} images already in {out}, {len(todo)} to go")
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
                    PriorRecord(str(name), int(m), float(a), float(q), "vis", float(c), {"checkpoint": cid}))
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
    from presist.mapping.priors_ray import add_ray_arguments  # no ray import: only the options

    add_ray_arguments(p, "vis")


def _add_train_arguments(t: argparse.ArgumentParser) -> None:
    from presist.persistence.vis.train import PAPER

    t.add_argument("datasets", nargs="+", metavar="DATASET", help="presist dataset folders")
    t.add_argument("--priors", nargs="+", required=True, metavar="P",
                   help="one priors.jsonl per dataset, same order (Lang pseudo-labels; oracle on synthetic stores)")
    t.add_argument("--out", required=True, metavar="CKPT", help="checkpoint to write; CKPT.train-state makes a rerun resume")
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
    m.add_argument("--lora-rank", type=int)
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
    o.add_argument("--lr", type=float)
    o.add_argument("--batch-size", type=int, help="masks per step")
    o.add_argument("--masks-per-image", type=int)
    o.add_argument("--instances-per-epoch", type=int)
    o.add_argument("--epochs", type=int)
    o.add_argument("--patience", type=int, help="epochs without validation gain before stopping")
    o.add_argument("--val-fraction", type=float, help="share of images held out (default 0.15)")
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
    o.add_argument("--seed", type=int)
    o.add_argument("--no-progress", action="store_true")


def add_arguments(parser: argparse.ArgumentParser, source: str | None = None) -> None:
    """``source="vis"``: the options of ``presist priors vis``; None: the ``presist vis`` command."""
    if source == "vis":
        _add_priors_arguments(parser)
        return
    sub = parser.add_subparsers(dest="vis_command", metavar="ACTION", required=True)
    t = sub.add_parser("train", help="train PreSIST-Vis on datasets + priors files -> checkpoint")
    _add_train_arguments(t)
    pr = sub.add_parser("predict", help="the same as `presist priors vis`")
    pr.add_argument("dataset", metavar="DATASET", help="presist dataset folder")
    pr.add_argument("--out", required=True, metavar="PRIORS_JSONL", help="where to write priors.jsonl")
    _add_priors_arguments(pr)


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
                "balance", "lr_schedule", "confidence_target", "color_jitter", "channel_shuffle", "seed"):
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
    prog = "presist vis train" if action == "train" else "presist priors vis" if action is None else "presist vis predict"
    try:
        if action == "train":
            mcfg, tcfg = _train_configs(args)
            res = train_on_datasets(args.datasets, args.priors, args.out, mcfg, tcfg, device=args.device,
                                    progress=not args.no_progress)
            best = res.history[res.best_epoch] if res.history else {}
            print(f"{prog}: {res.path}: best epoch {res.best_epoch}/{res.epochs_run} "
                  f"(val loss {res.best_val:.4f}, median |log q25 err| {best.get('val_median_abs_log_q25', float('nan')):.3f}"
                  f"); {res.seconds:.1f} s")
            return 0
        info = predict_dataset(args.dataset, args.out, args.checkpoint, args.role, args.weights, args.device)
    except (VisError, DatasetError, PriorsFileError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    n_img = max(info["predicted_images"], 1)
    print(f"{prog}: {info['masks']} masks of {info['images']} {args.role} images → {args.out} "
          f"(checkpoint {info['checkpoint']}, {info['device']}; {info['predicted_images']} images predicted, "
          f"{1000 * info['model_s'] / n_img:.0f} ms per image; predictor time {info['seconds']:.2f} s)")
    return 0


def _run_ray(args: argparse.Namespace, prog: str) -> int:
    from presist.mapping.ray_cluster import RayUnavailableError
    from presist.persistence.vis.model import VisError

    try:
        info = vis_priors_ray(args.dataset, args.out, args.ray, args.checkpoint, args.role, args.weights, args.device,
                              threads=args.threads, workers=args.ray_workers, batch_images=args.ray_batch)
    except (VisError, DatasetError, PriorsFileError, ValueError, RayUnavailableError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    n_img = max(info["predicted_images"], 1)
    print(f"{prog}: {info['masks']} masks of {info['images']} {args.role} images → {args.out} "
          f"(checkpoint {info['checkpoint']}, {info['device']}; {info['predicted_images']} images predicted, "
          f"{1000 * info['model_s'] / n_img:.0f} ms per image in the actors; {info['seconds']:.2f} s)")
    return 0


def offline_training_data(seeds: Iterable[int], work: str | Path,
                          log: Callable[[str], None] = print) -> tuple[list[str], list[str]]:
    """(datasets, priors files) the offline model trains on: a default-preset store per seed in
    ``work`` and its ``oracle-context`` priors of all images (made once, reused by a rerun).

    Why ``oracle-context`` (each track's context lifetime from placement) and not ``oracle`` (the
    remaining life at the image's time): it stands in for PreSIST-Lang pseudo-labels, which a VLM
    reads off the image, and an image shows the context but not how long an object has been there.
    The residual oracle's age-dependent part is invisible to any image model: noise to fit.
    """
    from presist.mapping import priors as priors_cli
    from presist.mapping.synth import generate

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    datasets, priors = [], []
    for s in seeds:
        d, p = work / f"store_s{s}", work / f"store_s{s}.oracle-context.jsonl"
        if not (d / "dataset.json").exists():
            log(f"vis: synthetic store of seed {s} -> {d}")
            generate(d, preset="default", seed=s)
        if not p.exists() and priors_cli.main(["oracle-context", str(d), "--role", "all", "--out", str(p)]) != 0:
            raise ValueError(f"presist priors oracle-context {d} failed")
        datasets.append(str(d))
        priors.append(str(p))
    return datasets, priors


def demo_checkpoint(seed: int, work: str | Path, log: Callable[[str], None] = print) -> Path:
    """The checkpoint ``presist demo`` uses for a store of ``seed``: the shipped one, unless it was
    trained on that very seed (then one is trained in ``work`` with the shipped recipe on as many
    other seeds, ~19 min of CPU plus ~1-2 min per store), or the file is missing."""
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT, OFFLINE_MODEL, OFFLINE_TRAIN, TRAIN_SEEDS

    if seed not in TRAIN_SEEDS and DEFAULT_CHECKPOINT.exists():
        return DEFAULT_CHECKPOINT
    seeds = [s for s in range(seed + 1, seed + 100) if s != seed][:len(TRAIN_SEEDS)]
    why = "it was trained on this seed" if seed in TRAIN_SEEDS else f"{DEFAULT_CHECKPOINT} is missing"
    log(f"vis: training a checkpoint on stores of seeds {seeds} ({why})")
    datasets, priors = offline_training_data(seeds, work, log=log)
    out = Path(work) / "vis.pt"
    train_on_datasets(datasets, priors, out, OFFLINE_MODEL, OFFLINE_TRAIN, log=log)
    return out


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "vis", argv)


if __name__ == "__main__":
    sys.exit(main())
