"""Training PreSIST-Vis on prepared images (``VisImage`` with targets), resumable.

Loss per mask: Huber on each standardized target (δ per target) + ``confidence_weight`` × BCE on
the confidence logit. The confidence target (``confidence_target``):

* ``"error"`` (default): 1 when the prediction of both targets is within its Huber δ of the label
  (standardized units), else 0, from the detached prediction: the head learns how likely its own
  answer is close, which is what a map needs from it and works for labels without a confidence
  (``oracle``);
* ``"label"``: the teacher's confidence (PreSIST-Lang writes one), as a soft BCE target; masks
  without one fall back to ``"error"``.

Sampling: every step draws images uniformly (so every image counts equally, however many masks
it has) and up to ``masks_per_image`` of its masks; a mask's loss is averaged within its image,
then over images. With ``balance`` > 0 a mask weighs count(its log-q25 bin)^-balance, an image is
drawn in proportion to its masks' weight sum and its loss is their weighted mean (so every mask's
expected weight is its own), and validation uses the same weights. AdamW, linear warm-up, then a
constant or cosine lr. Validation on whole held-out images; the best epoch's weights are kept,
training stops after ``patience`` epochs without improvement. After every epoch the whole state
(model, optimizer, epoch, best weights, history) is saved next to the output, so an interrupted
run resumes where it stopped; epoch ``e`` draws from ``seed + e``, so resuming changes nothing.
Augmentation: horizontal mirroring (``hflip``) and, optionally, photometric jitter
(``color_jitter``, ``channel_shuffle``; drawn from the same stream, only when on).
"""
from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from presist.persistence.config import DictConfig
from presist.persistence.vis.checkpoint import load_checkpoint, model_state, save_checkpoint
from presist.persistence.vis.data import VisImage, split_by_image
from presist.persistence.vis.model import TargetStats, VisConfig, VisError, VisModel, flip_boxes

__all__ = ["PAPER", "SELECT", "TrainConfig", "TrainResult", "balance_weights", "state_path", "train"]

# Stopping rules (TrainConfig.select) -> the history column each one minimizes (None: the last epoch).
SELECT: dict[str, str | None] = {"loss": "val_loss", "median": "val_median_abs_log_q25", "last": None}

# The paper's values (PreSIST-Vis on DINOv2 ViT-L with LoRA); the defaults below are CPU-sized.
PAPER: dict[str, Any] = {"lr": 1e-5, "batch_size": 32, "instances_per_epoch": 64_000, "epochs": 100, "patience": 10}


@dataclass
class TrainConfig(DictConfig):
    lr: float = 1e-3
    weight_decay: float = 0.05
    batch_size: int = 32  # instances (masks) per step
    masks_per_image: int = 8  # at most this many masks of one image per step (images per step = batch / this)
    instances_per_epoch: int = 1024
    epochs: int = 20
    patience: int = 10  # epochs without validation gain before stopping
    val_fraction: float = 0.15  # random whole images held out, when no validation images are given
    # The epoch kept (and what ``patience`` counts): "loss" = the lowest validation loss (balanced
    # when ``balance`` > 0: the training objective, every log-q25 bin weighed as in training);
    # "median" = the lowest median |log q25 error| over the validation masks (plain: on a store
    # 86 % shelf stock it is shelf stock's error, and the training mean already scores well);
    # "last" = the last epoch (no early stop). Every epoch's history records all of them.
    select: str = "loss"
    huber_delta: tuple[float, float] = (1.0, 1.0)  # per target, standardized units
    confidence_weight: float = 0.2
    confidence_target: str = "error"  # error | label
    warmup_steps: int = 50  # linear lr warm-up (a random-init ViT diverges without it at lr 1e-3)
    # constant | cosine (decay to 0 over all ``epochs``: the last epochs average out the noise of
    # small batches instead of jumping between minibatch optima; early stopping still applies)
    lr_schedule: str = "constant"
    hflip: bool = True  # mirror images (and their masks) half of the time
    # Photometric augmentation, per training image: log-normal brightness, contrast, saturation
    # and per-channel gains of this sigma (0 = off), and the colour channels permuted with
    # probability ``channel_shuffle``. Why: a store's shirts, boxes and posters have their own
    # colours, and a from-scratch backbone remembers the colours of the few shoppers it saw
    # rather than their shape.
    color_jitter: float = 0.0
    channel_shuffle: float = 0.0
    # Target balancing: a mask weighs count(its log-q25 bin)^-balance (bins of ``balance_bin``
    # natural-log units over the training masks, mean weight 1; the bin of the image's
    # ``balance_key`` when it has one). 0 = off (every image equally likely, masks averaged within it). With one context holding most masks (shelf stock: 86 %
    # of a store's), an unbalanced Huber fit learns that context's value for everything.
    balance: float = 0.0
    balance_bin: float = 1.0
    seed: int = 0

    _error = VisError

    def __post_init__(self) -> None:
        self.huber_delta = tuple(float(v) for v in self.huber_delta)  # type: ignore[assignment]
        if self.lr_schedule not in ("constant", "cosine"):
            raise VisError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")
        if self.select not in SELECT:
            raise VisError(f"select must be one of {', '.join(SELECT)}, got {self.select!r}")
        if self.confidence_target not in ("error", "label"):
            raise VisError(f"confidence_target must be 'error' or 'label', got {self.confidence_target!r}")
        for name in ("batch_size", "masks_per_image", "instances_per_epoch", "epochs"):
            if getattr(self, name) < 1:
                raise VisError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or len(self.huber_delta) != 2 or min(self.huber_delta) <= 0:
            raise VisError("lr and both huber_delta values must be > 0")
        if self.color_jitter < 0 or not 0.0 <= self.channel_shuffle <= 1.0:
            raise VisError(f"color_jitter must be >= 0 and channel_shuffle a probability in [0, 1], got "
                           f"{self.color_jitter}, {self.channel_shuffle}")
        if not 0.0 <= self.balance <= 1.0 or self.balance_bin <= 0:
            raise VisError(f"balance must be in [0, 1] (0 = off, 1 = every log-q25 bin weighs the same) and "
                           f"balance_bin > 0, got {self.balance}, {self.balance_bin}")

    @property
    def recolors(self) -> bool:
        """Whether training images get the photometric augmentation."""
        return self.color_jitter > 0 or self.channel_shuffle > 0

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        d["huber_delta"] = list(self.huber_delta)
        return d


@dataclass
class TrainResult:
    path: Path
    epochs_run: int
    best_epoch: int
    best_val: float
    history: list[dict[str, float]]
    resumed_from: int  # epochs found done in the state file (0: fresh)
    seconds: float


def state_path(out: str | os.PathLike[str]) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".train-state")


@dataclass
class Progress:
    """Where an interrupted training (or adaptation) goes on from: the epoch reached, the
    stopping rule's state and the best weights so far."""

    start_epoch: int
    best_val: float
    best_epoch: int
    bad_epochs: int
    history: list[dict[str, Any]]
    best_state: dict[str, Any]


def resume_progress(out: str | os.PathLike[str], fingerprint: str, model: VisModel, opt: torch.optim.Optimizer,
                    mismatch: str, stage: str, log: Callable[[str], None], best_epoch: int = -1) -> Progress:
    """The progress saved beside ``out`` (model and optimizer restored in place) if its fingerprint
    is ``fingerprint``, else a fresh start; a state of other inputs is refused with ``mismatch``
    (what differs, and how to start over)."""
    sp = state_path(out)
    fresh = Progress(0, math.inf, best_epoch, 0, [], model_state(model))
    if not sp.exists():
        return fresh
    st = load_checkpoint(sp)
    if st.get("fingerprint") != fingerprint:
        raise VisError(f"{sp} holds {mismatch}")
    model.load_state_dict(st["model"], strict=False)
    opt.load_state_dict(st["optimizer"])
    log(f"{stage}: resuming after epoch {st['epoch']} from {sp}")
    return Progress(st["epoch"], st["best_val"], st["best_epoch"], st["bad_epochs"], list(st["history"]),
                    st["best_model"])


# Options added after checkpoints were shipped: at these values they change nothing, and leaving
# them out of the fingerprint keeps older finished trainings recognised.
_LATER_DEFAULTS: dict[str, Any] = {"surround": 0, "color_jitter": 0.0, "channel_shuffle": 0.0, "select": "loss"}


def _fingerprint(images: Sequence[VisImage], mcfg: VisConfig, tcfg: TrainConfig,
                 val_images: Sequence[VisImage] | None = None) -> str:
    def items(d: dict[str, Any], free: tuple[str, ...] = ()) -> list[tuple[str, Any]]:
        return sorted((k, v) for k, v in d.items()
                      if k not in free and not (k in _LATER_DEFAULTS and v == _LATER_DEFAULTS[k]))

    h = hashlib.sha1()
    h.update(repr(items(mcfg.to_dict())).encode())
    # epochs / patience may change between runs: more epochs continue a finished training (not
    # with the cosine schedule, whose every step depends on the number of epochs).
    free = ("patience",) if tcfg.lr_schedule == "cosine" else ("epochs", "patience")
    h.update(repr(items(tcfg.to_dict(), free)).encode())
    def add(ims: Sequence[VisImage]) -> None:
        for im in ims:
            h.update(im.name.encode())
            h.update(np.ascontiguousarray(im.z).tobytes())
            h.update(np.ascontiguousarray(im.weights[:, ::4, ::4]).tobytes())
            if im.balance_key is not None:  # absent: the older hash
                h.update(b"\0balance\0" + np.ascontiguousarray(im.balance_key, dtype=np.float32).tobytes())

    add(images)
    if val_images is not None:  # a validation set of its own (split by store); absent: the older hash
        h.update(b"\0validation\0")
        add(val_images)
    return h.hexdigest()


class _TokenCache:
    """Patch tokens of a frozen backbone, computed once per (image, flip): with nothing in the
    backbone to train, a step costs only the queries and the head."""

    def __init__(self, model: VisModel, device: torch.device):
        self.model, self.device = model, device
        self.cache: dict[tuple[int, bool], torch.Tensor] = {}

    def __call__(self, im: VisImage, flip: bool) -> torch.Tensor:
        key = (id(im), flip)
        if key not in self.cache:
            x = torch.from_numpy(im.image).to(self.device)
            with torch.no_grad():
                self.cache[key] = self.model.encode((x.flip(-1) if flip else x)[None])[0]
        return self.cache[key]


def _frozen_backbone(model: VisModel) -> bool:
    return not model.cfg.masked_only and not any(p.requires_grad for p in model.backbone.parameters())


def balance_weights(train: Sequence[VisImage], others: Sequence[VisImage], tcfg: TrainConfig) -> dict[int, np.ndarray]:
    """id(image) -> (M,) mask weights: count(log-q25 bin over the training masks)^-balance, mean 1
    over the training masks. A bin no training mask falls in (validation only) takes the rarest
    training bin's weight. ``balance == 0``: all ones."""
    def bins(im: VisImage) -> np.ndarray:
        key = im.z[:, 0] if im.balance_key is None else im.balance_key
        return np.floor(key / tcfg.balance_bin).astype(np.int64)

    if tcfg.balance == 0:
        return {id(im): np.ones(im.n_masks) for im in [*train, *others]}
    keys, counts = np.unique(np.concatenate([bins(im) for im in train]), return_counts=True)
    def weigh(im: VisImage) -> np.ndarray:
        b = bins(im)
        pos = np.clip(np.searchsorted(keys, b), 0, len(keys) - 1)
        c = np.where(keys[pos] == b, counts[pos], counts.min())
        return c.astype(np.float64) ** -tcfg.balance

    w = {id(im): weigh(im) for im in [*train, *others]}
    scale = float(np.mean(np.concatenate([w[id(im)] for im in train])))
    return {k: v / scale for k, v in w.items()}


def _batch_loss(model: VisModel, batch: list[tuple[VisImage, np.ndarray, bool]], stats_t: tuple[torch.Tensor, torch.Tensor],
                tcfg: TrainConfig, device: torch.device, cache: _TokenCache | None = None,
                weights: dict[int, np.ndarray] | None = None,
                outputs: list[torch.Tensor] | None = None,
                colors: list[np.ndarray] | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    mean, std = stats_t
    delta = torch.tensor(tcfg.huber_delta, device=device)
    losses, reg_parts, conf_parts = [], [], []
    imgs = torch.stack([torch.from_numpy(im.image) for im, _, _ in batch]).to(device)
    if colors is not None:
        imgs = recolor(imgs, colors)
    flips = [f for _, _, f in batch]
    if any(flips):
        imgs = torch.stack([im.flip(-1) if f else im for im, f in zip(imgs, flips)])
    if cache is not None:
        tokens = [cache(im, f) for im, _, f in batch]
    else:
        tokens = None if model.cfg.masked_only else model.encode(imgs)
    for b, (im, sel, flip) in enumerate(batch):
        w = torch.from_numpy(im.weights[sel]).to(device)
        labels = ids = None
        if flip:
            w = w.flip(-1)
        if model.cfg.masked_only:
            labels = torch.from_numpy(im.labels).to(device)
            labels = labels.flip(-1) if flip else labels
            ids = torch.from_numpy(im.mask_ids[sel]).to(device)
            out = model.forward_image(imgs[b], w, labels, ids)
        else:
            crop = None
            if model.crop_proj is not None:
                if im.boxes is None:
                    raise VisError(f"{im.name}: the model's context crop needs the masks' boxes (prepare it again)")
                bx = torch.from_numpy(im.boxes[sel]).to(device)
                # A frozen backbone (token cache) trains no crop encoder either.
                with torch.set_grad_enabled(torch.is_grad_enabled() and cache is None):
                    crop = model.crop_features(imgs[b], flip_boxes(bx) if flip else bx)
            out = model.forward_tokens(tokens[b], w, crop)
        if outputs is not None:
            outputs.append(out)
        z = (torch.from_numpy(im.z[sel]).to(device) - mean) / std
        err = out[:, :2] - z
        # Huber with its own δ per target (F.huber_loss takes one δ).
        reg = torch.where(err.abs() <= delta, 0.5 * err**2, delta * (err.abs() - 0.5 * delta)).sum(dim=1)
        close = (err.detach().abs() <= delta).all(dim=1).float()
        target = close
        if tcfg.confidence_target == "label" and im.confidence is not None:
            c = torch.from_numpy(im.confidence[sel]).to(device)
            target = torch.where(torch.isnan(c), close, c)
        conf = F.binary_cross_entropy_with_logits(out[:, 2], target, reduction="none")
        per_mask = reg + tcfg.confidence_weight * conf
        if weights is None:
            losses.append(per_mask.mean())
        else:  # balanced: the weighted mean; images are drawn in proportion to their weight sum
            wm = torch.from_numpy(weights[id(im)][sel]).to(device, torch.float32)
            losses.append((per_mask * wm).sum() / wm.sum())
        reg_parts.append(float(reg.detach().mean()))
        conf_parts.append(float(conf.detach().mean()))
    loss = torch.stack(losses).mean()  # every image weighs the same
    return loss, {"reg": float(np.mean(reg_parts)), "conf": float(np.mean(conf_parts))}


def color_params(rng: np.random.Generator, tcfg: TrainConfig) -> np.ndarray:
    """One training image's photometric augmentation: (7,) = log brightness, log contrast,
    log saturation, three log channel gains, and the channel permutation's index (0 = none)."""
    s = tcfg.color_jitter
    logs = rng.normal(0.0, s, size=6) if s > 0 else np.zeros(6)
    perm = int(rng.integers(1, 6)) if tcfg.channel_shuffle > 0 and rng.random() < tcfg.channel_shuffle else 0
    return np.append(logs, perm)


_PERMS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


def recolor(imgs: torch.Tensor, params: list[np.ndarray]) -> torch.Tensor:
    """(B, 3, H, W) images in [0, 255] and B ``color_params`` -> float images in [0, 255]."""
    out = []
    for x, p in zip(imgs.float(), params):
        b, c, sat, *gain, perm = (float(v) for v in p)
        x = x[list(_PERMS[int(perm)])] * torch.tensor(np.exp(gain), dtype=torch.float32, device=x.device).view(3, 1, 1)
        gray = x.mean(dim=0, keepdim=True)
        x = gray + math.exp(sat) * (x - gray)
        m = x.mean()
        x = (m + math.exp(c) * (x - m)) * math.exp(b)
        out.append(x.clamp(0.0, 255.0))
    return torch.stack(out)


def _evaluate(model: VisModel, images: Sequence[VisImage], stats_t, tcfg: TrainConfig, device: torch.device,
              cache: _TokenCache | None = None, weights: dict[int, np.ndarray] | None = None) -> dict[str, float]:
    """Validation loss: mean over images; balanced, the weighted mean over all masks (the training
    objective, so that the kept epoch is not the one that predicts the dominant context best)."""
    model.eval()
    vals, wsum, errs, mw = [], [], [], []
    with torch.no_grad():
        for im in images:
            sel = np.arange(im.n_masks)
            outs: list[torch.Tensor] = []
            loss, _ = _batch_loss(model, [(im, sel, False)], stats_t, tcfg, device, cache, weights, outs)
            vals.append(float(loss))
            wsum.append(1.0 if weights is None else float(weights[id(im)].sum()))
            z1 = outs[0][:, 0] * stats_t[1][0] + stats_t[0][0]
            errs.append((z1 - torch.from_numpy(im.z[:, 0]).to(device)).abs().double().cpu().numpy())
            mw.append(np.ones(im.n_masks) if weights is None else weights[id(im)])
    model.train()
    err, w = np.concatenate(errs), np.concatenate(mw)
    # Over all validation masks (the older history took the median of per-image medians): the
    # plain median is the typical mask's error, the balanced one weighs each mask as the loss does.
    return {"val_loss": float(np.average(vals, weights=wsum)), "val_median_abs_log_q25": float(np.median(err)),
            "val_median_abs_log_q25_balanced": weighted_median(err, w)}


def weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    """The smallest value whose cumulative weight reaches half the total."""
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(np.asarray(weights, dtype=np.float64)[order])
    return float(np.asarray(values)[order][np.searchsorted(cum, 0.5 * cum[-1])])


def train(
    images: Sequence[VisImage],
    out: str | os.PathLike[str],
    model_cfg: VisConfig | dict[str, Any] | None = None,
    train_cfg: TrainConfig | dict[str, Any] | None = None,
    device: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    provenance: dict[str, Any] | None = None,
    val_images: Sequence[VisImage] | None = None,
    card: dict[str, Any] | None = None,
    init: str | os.PathLike[str] | None = None,
) -> TrainResult:
    """Train (or resume, or reuse a finished) checkpoint at ``out`` from prepared images with targets.

    ``val_images``: the validation set (e.g. the images of a store not trained on); without it,
    ``val_fraction`` of the training images are held out at random. Near-duplicate frames of a
    walk through one store land on both sides of a random split, so early stopping on it looks
    better than it is on a new store. ``card``: the model card stored in the checkpoint (what it
    was trained on and how to describe it). ``init``: fine-tune a trained checkpoint (same model
    config; its weights and target statistics) instead of starting from random weights."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    mcfg = VisConfig.from_any(model_cfg)
    tcfg = TrainConfig.from_any(train_cfg)
    images = [im for im in images if im.n_masks > 0]
    if not images:
        raise VisError("no training images with masks and targets")
    if val_images is not None:
        val_images = [im for im in val_images if im.n_masks > 0]
        if not val_images:
            raise VisError("the validation images have no masks with targets")
    for im in [*images, *(val_images or [])]:
        if im.z is None:
            raise VisError(f"{im.name}: training needs targets (q25, q75) for every mask")
        if mcfg.masked_only and im.labels is None:
            raise VisError(f"{im.name}: masked_only needs the label image (prepare with keep_labels=True)")
    out = Path(out)
    fp = _fingerprint(images, mcfg, tcfg, val_images)
    init_sha1 = None
    if init is not None:
        init_sha1 = hashlib.sha1(Path(init).read_bytes()).hexdigest()
        fp = hashlib.sha1(f"{fp}:init:{init_sha1}".encode()).hexdigest()
    if out.exists():
        doc = load_checkpoint(out)
        t = doc.get("train", {})
        if doc.get("fingerprint") == fp and doc.get("finished") and (
                t.get("epochs_run", 0) >= tcfg.epochs or t.get("stopped_early")):
            log(f"vis train: {out} was trained on these data with this config; reused")
            return TrainResult(out, t["epochs_run"], t["best_epoch"], t["best_val"], t["history"], t["epochs_run"],
                               time.perf_counter() - t_start)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(tcfg.seed)
    model = VisModel(mcfg).to(dev)
    init_doc = None
    if init is not None:
        # Fine-tuning: the weights and the target statistics of a trained checkpoint (its head's
        # outputs keep their meaning, so training starts where that model predicts).
        from presist.persistence.vis.checkpoint import model_from_doc

        init_doc = load_checkpoint(init)
        if VisConfig.from_dict(init_doc["config"]).to_dict() != mcfg.to_dict():
            raise VisError(f"--init {init}: its model config differs from this training's; fine-tune with its "
                           "config (the same --offline / model flags it was trained with)")
        init_model, init_stats = model_from_doc(init_doc, where=f"checkpoint {init}")
        model.load_state_dict(init_model.state_dict())
        model.to(dev)
    if val_images is None:
        is_val = split_by_image([im.name for im in images], tcfg.val_fraction, tcfg.seed)
        tr = [im for im, v in zip(images, is_val) if not v]
        va = [im for im, v in zip(images, is_val) if v]
    else:
        tr, va = list(images), list(val_images)
    split = "given" if val_images is not None else ("frames" if va else "none")
    stats = TargetStats.fit(np.concatenate([im.z for im in tr])) if init_doc is None else init_stats
    bal = balance_weights(tr, va, tcfg) if tcfg.balance > 0 else None
    # Balanced: an image is drawn in proportion to its masks' weight sum (with the weighted mean
    # within it, every mask's expected weight is its own); unbalanced: uniformly.
    p_img = None if bal is None else np.array([bal[id(im)].sum() for im in tr]) / sum(bal[id(im)].sum() for im in tr)
    stats_t = (torch.tensor(stats.mean, device=dev, dtype=torch.float32),
               torch.tensor(stats.std, device=dev, dtype=torch.float32))
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tcfg.lr, weight_decay=tcfg.weight_decay)

    metric = SELECT[tcfg.select]
    sp = state_path(out)
    pr = resume_progress(out, fp, model, opt, "a training state for other data or another config; delete it to "
                         "start over, or rerun with the same datasets, priors and options to resume", "vis train", log)
    start_epoch, best_val, best_epoch, bad = pr.start_epoch, pr.best_val, pr.best_epoch, pr.bad_epochs
    history, best_state = pr.history, pr.best_state
    resumed_from = start_epoch

    img_per_step = max(1, math.ceil(tcfg.batch_size / tcfg.masks_per_image))
    steps = max(1, math.ceil(tcfg.instances_per_epoch / tcfg.batch_size))
    n_trainable = sum(p.numel() for p in params)
    if start_epoch == 0:
        log(f"vis train: {len(tr)} train / {len(va)} validation images "
            f"({sum(im.n_masks for im in tr)} / {sum(im.n_masks for im in va)} masks), "
            f"{n_trainable:,} trainable parameters, device {dev}")
    cache = _TokenCache(model, dev) if _frozen_backbone(model) else None
    if cache is not None and tcfg.recolors:
        raise VisError("color_jitter / channel_shuffle recolour the images the backbone sees, but a frozen backbone "
                       "(adapters none) encodes each image once: use adapters lora or full, or turn them off")
    if start_epoch == 0:
        # The zero-initialised head predicts the training mean: the loss to beat.
        base = _evaluate(model, va or tr, stats_t, tcfg, dev, cache, bal)
        history.append({"epoch": 0, "train_loss": float("nan"), **base})
        best_val, best_epoch = (base[metric] if metric else math.inf), 0
        log(f"vis epoch 0 ({'the initial model' if init is not None else 'predicts the training mean'}): "
            f"val {base['val_loss']:.4f}  "
            f"median |log q25 err| {base['val_median_abs_log_q25']:.3f} "
            f"(balanced {base['val_median_abs_log_q25_balanced']:.3f})")
    model.train()
    epoch = start_epoch
    for epoch in range(start_epoch, tcfg.epochs):
        if bad >= tcfg.patience:
            break
        rng = np.random.default_rng(tcfg.seed + 1000 + epoch)
        bar = tqdm(range(steps), desc=f"vis epoch {epoch + 1}/{tcfg.epochs}", unit="step", disable=not progress,
                   leave=False)
        run_loss = []
        for _ in bar:
            batch = []
            draw = (rng.integers(0, len(tr), size=img_per_step) if p_img is None
                    else rng.choice(len(tr), size=img_per_step, p=p_img))
            for i in draw:
                im = tr[i]
                k = min(tcfg.masks_per_image, im.n_masks)
                sel = np.sort(rng.choice(im.n_masks, size=k, replace=False))
                batch.append((im, sel, bool(tcfg.hflip and rng.random() < 0.5)))
            # Drawn only when on, so that runs without it keep their random stream.
            colors = [color_params(rng, tcfg) for _ in batch] if tcfg.recolors else None
            step = epoch * steps + len(run_loss)
            lr = tcfg.lr * min(1.0, (step + 1) / max(tcfg.warmup_steps, 1))
            if tcfg.lr_schedule == "cosine":
                lr *= 0.5 * (1.0 + math.cos(math.pi * step / (tcfg.epochs * steps)))
            for g in opt.param_groups:
                g["lr"] = lr
            loss, _ = _batch_loss(model, batch, stats_t, tcfg, dev, cache, bal, colors=colors)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            run_loss.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(run_loss[-20:]):.3f}")
        bar.close()
        row = {"epoch": epoch + 1, "train_loss": float(np.mean(run_loss))}
        row.update(_evaluate(model, va or tr, stats_t, tcfg, dev, cache, bal))
        history.append(row)
        if metric is None or row[metric] < best_val:
            best_val, best_epoch, bad = (row[metric] if metric else row["val_loss"]), epoch + 1, 0
            best_state = model_state(model)
        else:
            bad += 1
        save_checkpoint(sp, model, stats, fingerprint=fp, optimizer=opt.state_dict(), epoch=epoch + 1,
                        best_val=best_val, best_epoch=best_epoch, bad_epochs=bad, history=history,
                        best_model=best_state)
        log(f"vis epoch {epoch + 1}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f}  "
            f"median |log q25 err| {row['val_median_abs_log_q25']:.3f} "
            f"(balanced {row['val_median_abs_log_q25_balanced']:.3f})" + ("  *" if bad == 0 else ""))
    epochs_run = len(history) - 1
    stopped_early = bad >= tcfg.patience
    model.load_state_dict(best_state, strict=False)
    model.cpu()
    save_checkpoint(out, model, stats, fingerprint=fp, finished=True, train_config=tcfg.to_dict(),
                    train={"epochs_run": epochs_run, "stopped_early": stopped_early, "best_epoch": best_epoch, "best_val": best_val,
                           "history": history, "n_train_images": len(tr), "n_val_images": len(va),
                           "val_images": [im.name for im in va], "val_split": split, "select": tcfg.select,
                           "select_metric": metric or "last epoch",
                           "init": None if init is None else {"path": str(Path(init).resolve()), "sha1": init_sha1[:16]}},
                    provenance=provenance or {}, card=card or {})
    return TrainResult(out, epochs_run, best_epoch, best_val, history, resumed_from, time.perf_counter() - t_start)
