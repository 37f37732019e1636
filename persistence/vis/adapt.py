"""Specialising a PreSIST-Vis model from censored lifetimes (``presist vis adapt``; beyond the paper).

What a deployed map observes about a masked object is not its lifetime but a bound on it: seen
present until ``lo`` (seconds after its image's time) and missed from ``hi``, the remaining life T
lies in (lo, hi] (interval-censored); still seen at the last query, T > lo (right-censored,
``hi = inf``). ``reloc.vis_adapt`` turns a map and its evidence log into these bounds; this
module fine-tunes a checkpoint on them. No ground truth is involved.

Loss per mask with a bound: the negative log-likelihood of the bound under the Weibull that the
predicted (q25, q75) define (closed form, ``persistence.weibull``),

    -log P(lo < T <= hi) = H(lo) - log(1 - exp(-(H(hi) - H(lo)))),   H(t) = (t / λ)^k,

and H(lo) alone when right-censored, taken as log(1 + nll) (``robust``: a mask far in the
predicted tail pulls with a bounded weight). Plus ``anchor`` x the Huber distance (standardized units) of
every mask's prediction to the base model's own: the base prediction is the prior that the
evidence moves, and masks without evidence stay where the base put them. Masks are balanced by the
base model's predicted log-q25 bin (as training balances by the label's; no truth needed), images
are drawn in proportion to their masks' weight, gradients are clipped (a base model that is far
off gives one mask a huge H). The photometric augmentation is the base training's.

Validation: whole images in contiguous blocks of the image order (a walk's neighbouring frames
see the same objects), the same objective; the epoch with the lowest validation loss is kept
(``select="last"``: the last). Resumable like training: the whole state after every epoch.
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

from presist.persistence.config import DictConfig
from presist.persistence.vis.checkpoint import load_checkpoint, load_model, model_state, save_checkpoint
from presist.persistence.vis.data import VisImage
from presist.persistence.vis.model import VisError, VisModel
from presist.persistence.vis.train import TrainConfig, color_params, recolor, resume_progress, state_path
from presist.persistence.weibull import A25, A75

__all__ = ["AdaptConfig", "AdaptResult", "Bounds", "adapt", "censored_nll", "weibull_log_terms"]


@dataclass
class Bounds:
    """One image's censored remaining lives, aligned with its VisImage's masks."""

    lo: np.ndarray  # (M,) seconds after the image's time the object was last seen present (0: only in the image)
    hi: np.ndarray  # (M,) seconds after the image's time it was first missed after lo; inf: right-censored
    has: np.ndarray  # (M,) bool: the mask has a bound (some query saw or missed it)

    def __post_init__(self) -> None:
        self.lo = np.asarray(self.lo, dtype=np.float64)
        self.hi = np.asarray(self.hi, dtype=np.float64)
        self.has = np.asarray(self.has, dtype=bool)
        ok = self.lo[self.has] >= 0
        if not (np.all(ok) and np.all(self.hi[self.has] > self.lo[self.has])):
            raise VisError("censored bounds need 0 <= lo < hi (hi = inf: right-censored) for every mask with a bound")


@dataclass
class AdaptConfig(DictConfig):
    lr: float = 2e-4  # a fifth of the offline recipe's peak: a small step from the base
    weight_decay: float = 0.05
    epochs: int = 30
    patience: int = 10
    images_per_step: int = 4
    warmup_steps: int = 20
    anchor: float = 0.5  # weight of the Huber distance to the base model's prediction (every mask)
    huber_delta: float = 1.0
    balance: float = 0.75  # by the base model's predicted log-q25 bin (1.0 natural-log units)
    grad_clip: float = 1.0
    # log(1 + nll) instead of the nll: a mask whose evidence lies far in the base model's tail
    # (H = (t / λ)^k of 10^4 and more: a point mis-associated, a false detection, or a base model
    # that is far off) pulls with a bounded, not an exponential, weight; masks that agree with
    # the prediction keep the likelihood's own gradient.
    robust: bool = True
    val_fraction: float = 0.2  # whole images, contiguous blocks
    val_blocks: int = 5
    select: str = "loss"  # loss | last
    hflip: bool = True
    seed: int = 0

    _error = VisError

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.epochs < 1 or self.images_per_step < 1 or self.patience < 1:
            raise VisError("lr must be > 0 and epochs, images_per_step, patience >= 1")
        if self.anchor < 0 or self.huber_delta <= 0 or self.grad_clip <= 0:
            raise VisError("anchor must be >= 0, huber_delta and grad_clip > 0")
        if not 0.0 <= self.balance <= 1.0:
            raise VisError(f"balance must be in [0, 1], got {self.balance}")
        if not 0.0 <= self.val_fraction < 1.0 or self.val_blocks < 1:
            raise VisError(f"val_fraction must be in [0, 1) and val_blocks >= 1, got {self.val_fraction}, {self.val_blocks}")
        if self.select not in ("loss", "last"):
            raise VisError(f"select must be 'loss' or 'last', got {self.select!r}")


@dataclass
class AdaptResult:
    path: Path
    epochs_run: int
    best_epoch: int
    history: list[dict[str, float]]
    resumed_from: int
    seconds: float
    n_train_images: int
    n_val_images: int


def weibull_log_terms(out: torch.Tensor, stats_t: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Head outputs (M, >=2), standardized -> (k, ln λ) of the Weibull through (q25, q75), float64.

    ln q25 = ẑ1, ln q75 - ln q25 = ln(1 + e^ẑ2) (``decode``), k = (a75 - a25) / that, ln λ = ln q25 - a25 / k.
    """
    mean, std = (t.to(out.device, torch.float64) for t in stats_t)
    z = out[:, :2].double() * std + mean
    z1 = z[:, 0].clamp(-30.0, 60.0)
    gap = torch.nn.functional.softplus(z[:, 1].clamp(-30.0, 30.0)).clamp_min(1e-9)
    k = (A75 - A25) / gap
    return k, z1 - A25 / k


def censored_nll(out: torch.Tensor, stats_t: tuple[torch.Tensor, torch.Tensor], lo: torch.Tensor,
                 hi: torch.Tensor) -> torch.Tensor:
    """(M,) -log P(lo < T <= hi) under each mask's predicted Weibull; hi = inf: -log P(T > lo)."""
    k, ln_lam = weibull_log_terms(out, stats_t)
    lo = lo.to(out.device, torch.float64)
    hi = hi.to(out.device, torch.float64)

    def hazard(t: torch.Tensor) -> torch.Tensor:  # H(t) = (t / λ)^k; H(0) = 0 with a finite gradient
        pos = t > 0
        e = (k * (torch.log(torch.where(pos, t, torch.ones_like(t))) - ln_lam)).clamp(max=50.0)
        return torch.where(pos, torch.exp(e), torch.zeros_like(e))

    h_lo = hazard(lo)
    right = torch.isinf(hi)
    h_hi = hazard(torch.where(right, lo + 1.0, hi))
    gap = (h_hi - h_lo).clamp_min(1e-30)
    interval = h_lo - torch.log(-torch.expm1(-gap))
    return torch.where(right, h_lo, interval)


def _fingerprint(base_sha1: str, images: Sequence[VisImage], bounds: Sequence[Bounds], cfg: AdaptConfig) -> str:
    h = hashlib.sha1(base_sha1.encode())
    h.update(repr(sorted(cfg.to_dict().items())).encode())
    for im, b in zip(images, bounds):
        h.update(im.name.encode())
        h.update(np.ascontiguousarray(im.mask_ids).tobytes())
        h.update(np.ascontiguousarray(b.lo).tobytes() + np.ascontiguousarray(b.hi).tobytes() + b.has.tobytes())
    return h.hexdigest()


def blocked_split(n: int, fraction: float, blocks: int, seed: int) -> np.ndarray:
    """(n,) bool validation mask: ``fraction`` of the items in up to ``blocks`` contiguous runs."""
    val = np.zeros(n, dtype=bool)
    n_val = int(round(n * fraction))
    if n_val == 0 or n < 2:
        return val
    n_val = min(n_val, n - 1)
    blocks = max(1, min(blocks, n_val))
    edges = np.linspace(0, n, blocks + 1).round().astype(int)
    rng = np.random.default_rng(seed)
    sizes = np.diff(np.linspace(0, n_val, blocks + 1).round().astype(int))
    for b in range(blocks):  # one run per stretch of the sequence, at a seeded place inside it
        lo_, hi_ = edges[b], edges[b + 1]
        size = min(int(sizes[b]), hi_ - lo_)
        start = lo_ + int(rng.integers(0, max(hi_ - lo_ - size, 0) + 1))
        val[start:start + size] = True
    return val


def _bins_weights(base_z1: Sequence[np.ndarray], balance: float) -> list[np.ndarray]:
    """Per image (M,) weights count(bin of the base's log q25)^-balance, mean 1 over all masks."""
    if balance == 0:
        return [np.ones(len(z)) for z in base_z1]
    allz = np.concatenate(base_z1)
    keys, counts = np.unique(np.floor(allz), return_counts=True)
    w = [counts[np.searchsorted(keys, np.floor(z))].astype(np.float64) ** -balance for z in base_z1]
    scale = float(np.mean(np.concatenate(w)))
    return [x / scale for x in w]


def _image_loss(model: VisModel, im: VisImage, b: Bounds, base_out: torch.Tensor, w: np.ndarray,
                stats_t: tuple[torch.Tensor, torch.Tensor], cfg: AdaptConfig, device: torch.device,
                flip: bool = False, color: np.ndarray | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    img = torch.from_numpy(im.image).to(device)
    if color is not None:
        img = recolor(img[None], [color])[0]
    weights = torch.from_numpy(im.weights).to(device)
    boxes = None if im.boxes is None else torch.from_numpy(im.boxes).to(device)
    if flip:
        from presist.persistence.vis.model import flip_boxes

        img, weights = img.flip(-1), weights.flip(-1)
        boxes = None if boxes is None else flip_boxes(boxes)
    labels = ids = None
    if model.cfg.masked_only:
        if im.labels is None:
            raise VisError(f"{im.name}: masked_only needs the label image")
        labels = torch.from_numpy(im.labels).to(device)
        labels = labels.flip(-1) if flip else labels
        ids = torch.from_numpy(im.mask_ids).to(device)
    out = model.forward_image(img, weights, labels, ids, boxes)
    wt = torch.from_numpy(w).to(device, torch.float64)
    err = (out[:, :2] - base_out).abs().double()
    d = cfg.huber_delta
    anchor = torch.where(err <= d, 0.5 * err**2, d * (err - 0.5 * d)).sum(dim=1)
    loss_anchor = (anchor * wt).sum() / wt.sum()
    has = torch.from_numpy(b.has).to(device)
    if bool(has.any()):
        nll = censored_nll(out[has], stats_t, torch.from_numpy(b.lo[b.has]), torch.from_numpy(b.hi[b.has]))
        if cfg.robust:
            nll = torch.log1p(nll)
        wh = wt[has]
        loss_nll = (nll * wh).sum() / wh.sum()
        n_nll = float(wh.sum())
    else:
        loss_nll = torch.zeros((), dtype=torch.float64, device=device)
        n_nll = 0.0
    loss = loss_nll + cfg.anchor * loss_anchor
    return loss, {"nll": float(loss_nll.detach()), "anchor": float(loss_anchor.detach()), "nll_weight": n_nll}


def _evaluate(model: VisModel, images, bounds, base_outs, weights, stats_t, cfg, device) -> dict[str, float]:
    model.eval()
    nll, anc, wn, wa = [], [], [], []
    with torch.no_grad():
        for im, b, bo, w in zip(images, bounds, base_outs, weights):
            _, parts = _image_loss(model, im, b, bo, w, stats_t, cfg, device)
            nll.append(parts["nll"])
            wn.append(parts["nll_weight"])
            anc.append(parts["anchor"])
            wa.append(float(w.sum()))
    model.train()
    wn_a, wa_a = np.asarray(wn), np.asarray(wa)
    val_nll = float(np.average(nll, weights=wn_a)) if wn_a.sum() > 0 else float("nan")
    val_anchor = float(np.average(anc, weights=wa_a))
    total = (0.0 if math.isnan(val_nll) else val_nll) + cfg.anchor * val_anchor
    return {"val_loss": total, "val_nll": val_nll, "val_anchor": val_anchor}


def adapt(
    base: str | os.PathLike[str],
    images: Sequence[VisImage],
    bounds: Sequence[Bounds],
    out: str | os.PathLike[str],
    cfg: AdaptConfig | dict[str, Any] | None = None,
    device: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    card: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> AdaptResult:
    """Fine-tune checkpoint ``base`` on censored bounds of ``images``' masks; write ``out`` (resumable)."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    acfg = AdaptConfig.from_any(cfg)
    if len(images) != len(bounds):
        raise VisError(f"need one Bounds per image ({len(images)} images, {len(bounds)} bounds)")
    for im, b in zip(images, bounds):
        if len(b.lo) != im.n_masks:
            raise VisError(f"{im.name}: {len(b.lo)} bounds for {im.n_masks} masks")
    keep = [i for i, im in enumerate(images) if im.n_masks > 0]
    images, bounds = [images[i] for i in keep], [bounds[i] for i in keep]
    n_bounded = sum(int(b.has.sum()) for b in bounds)
    if n_bounded == 0:
        raise VisError("no mask has a censored life (no query saw or missed any masked object of these images): "
                       "nothing to adapt to; localize more queries with --update --evidence LOG first")
    base = Path(base)
    base_sha1 = hashlib.sha1(base.read_bytes()).hexdigest()
    fp = _fingerprint(base_sha1, images, bounds, acfg)
    out = Path(out)
    if out.exists():
        doc = load_checkpoint(out)
        a = doc.get("adapt", {})
        if doc.get("fingerprint") == fp and doc.get("finished"):
            log(f"vis adapt: {out} was adapted from these data with this config; reused")
            return AdaptResult(out, a["epochs_run"], a["best_epoch"], a["history"], a["epochs_run"],
                               time.perf_counter() - t_start, a["n_train_images"], a["n_val_images"])
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, stats, base_doc = load_model(base)
    model.to(dev)
    stats_t = (torch.tensor(stats.mean, dtype=torch.float64), torch.tensor(stats.std, dtype=torch.float64))
    tcfg = TrainConfig.from_any({k: v for k, v in (base_doc.get("train_config") or {}).items()
                                 if k in TrainConfig.__dataclass_fields__})
    # The base model's own predictions: the anchor, and the bins that balance the masks.
    model.eval()
    with torch.no_grad():
        base_outs = []
        for im in images:
            labels = None if im.labels is None else torch.from_numpy(im.labels).to(dev)
            boxes = None if im.boxes is None else torch.from_numpy(im.boxes).to(dev)
            o = model.forward_image(torch.from_numpy(im.image).to(dev), torch.from_numpy(im.weights).to(dev), labels,
                                    torch.from_numpy(im.mask_ids).to(dev), boxes)
            base_outs.append(o[:, :2].detach().clone())
    base_z1 = [(o[:, 0].double().cpu().numpy() * stats.std[0] + stats.mean[0]) for o in base_outs]
    weights = _bins_weights(base_z1, acfg.balance)
    model.train()

    is_val = blocked_split(len(images), acfg.val_fraction, acfg.val_blocks, acfg.seed)
    tr = [i for i in range(len(images)) if not is_val[i]]
    va = [i for i in range(len(images)) if is_val[i]]
    # Drawn in proportion to the weight of their bounded masks (images with no bound still anchor).
    mass = np.array([weights[i][bounds[i].has].sum() + 0.1 * weights[i].sum() / max(len(weights[i]), 1) for i in tr])
    p_img = mass / mass.sum()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=acfg.lr, weight_decay=acfg.weight_decay)
    steps = max(1, math.ceil(len(tr) / acfg.images_per_step))

    sp = state_path(out)
    pr = resume_progress(out, fp, model, opt, "an adaptation state for another base, other evidence or another "
                         "config; delete it to start over, or rerun with the same inputs to resume", "vis adapt", log,
                         best_epoch=0)
    start_epoch, best_val, best_epoch, bad = pr.start_epoch, pr.best_val, pr.best_epoch, pr.bad_epochs
    history, best_state = pr.history, pr.best_state
    resumed_from = start_epoch

    def evaluate() -> dict[str, float]:
        idx = va or tr
        return _evaluate(model, [images[i] for i in idx], [bounds[i] for i in idx], [base_outs[i] for i in idx],
                         [weights[i] for i in idx], stats_t, acfg, dev)

    if start_epoch == 0:
        log(f"vis adapt: {len(tr)} train / {len(va)} validation images, {n_bounded} masks with a censored life "
            f"({sum(int((b.has & np.isinf(b.hi)).sum()) for b in bounds)} right-censored) of "
            f"{sum(im.n_masks for im in images)}")
        row0 = {"epoch": 0, "train_loss": float("nan"), **evaluate()}
        history.append(row0)
        best_val = row0["val_loss"] if acfg.select == "loss" else math.inf
        log(f"vis adapt epoch 0 (the base model): val {row0['val_loss']:.4f} (nll {row0['val_nll']:.4f}, "
            f"anchor {row0['val_anchor']:.4f})")
    for epoch in range(start_epoch, acfg.epochs):
        if bad >= acfg.patience:
            break
        rng = np.random.default_rng(acfg.seed + 2000 + epoch)
        run = []
        bar = tqdm(range(steps), desc=f"vis adapt {epoch + 1}/{acfg.epochs}", unit="step", disable=not progress,
                   leave=False)
        for _ in bar:
            draw = rng.choice(len(tr), size=acfg.images_per_step, p=p_img)
            flips = [bool(acfg.hflip and rng.random() < 0.5) for _ in draw]
            colors = [color_params(rng, tcfg) if tcfg.recolors else None for _ in draw]
            step = epoch * steps + len(run)
            for g in opt.param_groups:
                g["lr"] = acfg.lr * min(1.0, (step + 1) / max(acfg.warmup_steps, 1))
            losses = []
            for j, f, c in zip(draw, flips, colors):
                i = tr[j]
                loss_i, _ = _image_loss(model, images[i], bounds[i], base_outs[i], weights[i], stats_t, acfg, dev, f, c)
                losses.append(loss_i)
            loss = torch.stack(losses).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, acfg.grad_clip)
            opt.step()
            run.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(run[-20:]):.3f}")
        bar.close()
        row = {"epoch": epoch + 1, "train_loss": float(np.mean(run)), **evaluate()}
        history.append(row)
        if acfg.select == "last" or row["val_loss"] < best_val:
            best_val, best_epoch, bad = row["val_loss"], epoch + 1, 0
            best_state = model_state(model)
        else:
            bad += 1
        save_checkpoint(sp, model, stats, fingerprint=fp, optimizer=opt.state_dict(), epoch=epoch + 1,
                        best_val=best_val, best_epoch=best_epoch, bad_epochs=bad, history=history,
                        best_model=best_state)
        log(f"vis adapt epoch {epoch + 1}: train {row['train_loss']:.4f}  val {row['val_loss']:.4f} "
            f"(nll {row['val_nll']:.4f}, anchor {row['val_anchor']:.4f})" + ("  *" if bad == 0 else ""))
    epochs_run = len(history) - 1
    model.load_state_dict(best_state, strict=False)
    model.cpu()
    extra = {k: base_doc[k] for k in ("train_config", "train") if k in base_doc}
    save_checkpoint(out, model, stats, fingerprint=fp, finished=True, adapt_config=acfg.to_dict(),
                    adapt={"epochs_run": epochs_run, "best_epoch": best_epoch, "best_val": best_val, "history": history,
                           "n_train_images": len(tr), "n_val_images": len(va), "masks_bounded": n_bounded,
                           "base_sha1": base_sha1[:16], "val_images": [images[i].name for i in va]},
                    provenance={**(base_doc.get("provenance") or {}), "adapt": provenance or {}},
                    card=card or base_doc.get("card") or {}, **extra)
    return AdaptResult(out, epochs_run, best_epoch, history, resumed_from, time.perf_counter() - t_start,
                       len(tr), len(va))
