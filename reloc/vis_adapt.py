"""``presist vis adapt CKPT MAPDIR DATASET --evidence LOG --out CKPT2``: specialise PreSIST-Vis to a
deployment from what its map observed (beyond the paper, which names fine-tuning on in-domain
persistence data as the next step). No ground truth is read: the dataset is loaded without
tracks.jsonl, and only its map images, their instance masks and times are used.

From the map and its evidence logs (``presist localize MAPDIR DATASET --update --evidence LOG``),
per instance mask of a map image (image time t0):

* its points: the map points with an observation inside the mask in that image (the
  association's rule: the keypoint's pixel in the instance image) that are object points: inside
  some instance mask in at least ``min_inside`` (half) of their map observations;
* per query record after t0, ``rule="llr"`` (the default): the object's evidence is the sum over
  its searched points of each outcome's log-likelihood ratio under the detection model the
  record was written with, ln((1 - P_M) / P_F) for a detection and ln(P_M / (1 - P_F)) for a
  miss; the object is *seen* when that sum is at least ``min_llr``, *missed* when it is at most
  ``-min_llr`` and at least ``min_missed`` of its points were searched and missed; in between
  the query says nothing about it. A map point is a place, not an object: one detection is
  often a restocked look-alike in the slot or the background through a shopper's outline
  (inliers of departed points are common), one miss often an occlusion; the model's rates say
  how much each outcome is worth. ``rule="count"`` (kept to compare): seen when
  at least one of its points was detected, missed when none was and at least ``min_missed``
  were searched and missed;
* ``lo`` = the last time it was seen, minus t0 (0 when no query saw it: the map image did);
  ``hi`` = the first miss after that, minus t0, or inf (right-censored: still seen at the last
  query that looked). A mask no query looked at has no bound and is only anchored.

Then ``persistence.vis.adapt`` fine-tunes the checkpoint on these bounds (the censored Weibull
likelihood plus an anchor to the base model's own predictions). The output checkpoint's card
keeps the base model's and adds the store (role ``adapt``) and the counts; its priors on this
store are what the adaptation is for, so ``presist priors vis`` does not refuse them.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

__all__ = ["MIN_LLR", "RULES", "MaskBounds", "add_arguments", "add_parser", "evidence_bounds", "main", "parse_rule",
           "record_llr", "rule_text", "run", "run_adapt"]


@dataclass
class MaskBounds:
    """Censored remaining lives of the map images' masks, from evidence logs."""

    bounds: dict[tuple[str, int], tuple[float, float]]  # (image, mask id) -> (lo, hi) seconds after its image
    masks: int  # masks of the map images
    masks_with_points: int  # masks holding at least one map point
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def n_interval(self) -> int:
        return sum(1 for _, hi in self.bounds.values() if np.isfinite(hi))

    @property
    def n_right(self) -> int:
        return sum(1 for _, hi in self.bounds.values() if not np.isfinite(hi))


def _records(pmap: PersistentMap, logs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """Every query record of the logs (each checked against the map), in time order."""
    from presist.reloc.evidence.log import check_header, read_log
    from presist.reloc.evidence.model import EvidenceError

    out = []
    for log in logs:
        p = Path(log)
        if not p.is_file():
            raise EvidenceError(f"{p}: evidence log not found (make one with `presist localize MAPDIR DATASET "
                                f"--update --evidence {p}`)")
        contents = read_log(p)
        check_header(p, contents.header, pmap)
        out.extend(r for r in contents.records if r.get("detected") or r.get("missed"))
    return sorted(out, key=lambda r: float(r["time"]))


RULES = ("llr", "count")
MIN_LLR = 5.0  # a likelihood ratio of e^5 (about 150 : 1) either way: docs/vis-adapt.md, the bounds table


def parse_rule(text: str) -> dict[str, Any]:
    """``count`` / ``llr`` / ``llr:X`` (the scripts' short form) -> evidence_bounds' keywords."""
    rule, sep, x = text.partition(":")
    try:
        if rule not in RULES or (sep and rule != "llr"):
            raise ValueError
        return {"rule": rule, **({"min_llr": float(x) if x else MIN_LLR} if rule == "llr" else {})}
    except ValueError:
        raise ValueError(f"a bounds rule is one of {RULES} or llr:MIN_LLR (e.g. llr:10), got {text!r}") from None


def rule_text(kw: dict[str, Any]) -> str:
    """The short form of evidence_bounds' rule keywords (``count``, ``llr:5``)."""
    return "count" if kw.get("rule") == "count" else f"llr:{kw.get('min_llr', MIN_LLR):g}"


def record_llr(rec: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Per detected and per missed point of an evidence record, the log-likelihood ratio
    ln P(outcome | present) / P(outcome | departed) of the detection model it was written with:
    ln((1 - P_M) / P_F) for a detection, ln(P_M / (1 - P_F)) for a miss (P_F per observation
    where the record has one, else the record's): the evidence log's own per-observation ratio
    (``reloc.evidence.fold.record_likelihoods``), split into the detections' and the misses'."""
    from presist.reloc.evidence.fold import record_likelihoods

    llr = record_likelihoods(rec)[4]
    n = len(rec["detected"])
    return llr[:n], llr[n:]


def evidence_bounds(pmap: PersistentMap, ds: Dataset, logs: Sequence[str | Path], min_missed: int = 2,
                    min_inside: float = 0.5, log: Callable[[str], None] = print, rule: str = "llr",
                    min_llr: float = MIN_LLR) -> MaskBounds:
    """(lo, hi] per map-image mask that some query saw or missed (the module's rule)."""
    import scipy.sparse as sp

    from presist.mapping.association import observations_from_reconstruction, sample_masks

    if min_missed < 1 or not 0.0 <= min_inside <= 1.0:
        raise ValueError(f"min_missed must be >= 1 and min_inside in [0, 1], got {min_missed}, {min_inside}")
    if rule not in RULES or not min_llr > 0:
        raise ValueError(f"rule must be one of {RULES} and min_llr > 0, got {rule!r}, {min_llr}")
    rec = pmap.reconstruction
    in_map = {im.name for im in rec.images.values()}
    names = [im.name for im in ds.by_role("map") if im.name in in_map and ds.mask_path(im.name) is not None]
    if not names:
        raise ValueError(f"none of the map's images has an instance mask in {ds.root} (masks/<image>.png): "
                         "PreSIST-Vis adapts per mask")
    obs = observations_from_reconstruction(rec, None, names)
    masks = [ds.load_mask(n) for n in names]
    mids = sample_masks(obs.image_idx, obs.xy, masks)
    # An object's points: inside some instance mask in at least ``min_inside`` of their map
    # observations. A background point that one image sees through the edge of a passing
    # shopper's mask is inside it once and on the background elsewhere; its later detections
    # would say the shopper stayed.
    inside = np.bincount(obs.point_idx, weights=(mids > 0).astype(np.float64), minlength=obs.num_points)
    total = np.bincount(obs.point_idx, minlength=obs.num_points)
    object_point = inside >= min_inside * np.maximum(total, 1)
    hit = (mids > 0) & object_point[obs.point_idx]
    # One group per (image, mask id) that holds a point; its members are map rows.
    key = obs.image_idx[hit] * (int(mids.max()) + 1) + mids[hit]
    groups, g_of = np.unique(key, return_inverse=True)
    rows = pmap.rows_of(obs.point_ids[obs.point_idx[hit]])
    n_rows = len(pmap)
    incid = sp.csr_matrix((np.ones(len(rows)), (g_of, rows)), shape=(len(groups), n_rows))
    incid.data[:] = 1.0  # a point seen twice in one mask counts once
    incid.sum_duplicates()
    incid.data = np.minimum(incid.data, 1.0)

    recs = _records(pmap, logs)
    t_img = np.array([ds.image(n).time for n in names])[groups // (int(mids.max()) + 1)]
    n_masks = sum(len(ds.instances(n)) for n in names)
    if not recs:
        return MaskBounds({}, n_masks, len(groups), {"records": 0})
    times = np.array([float(r["time"]) for r in recs])

    def point_by_record(kind: str, value: Callable[[int], np.ndarray]) -> sp.csc_matrix:
        """(map rows, records) sparse: ``value(j)`` at each of record j's ``kind`` points."""
        rr, cc, vv = [], [], []
        for j, r in enumerate(recs):
            if r[kind]:
                rr.append(pmap.rows_of(r[kind]))
                cc.append(np.full(len(r[kind]), j))
                vv.append(value(j))
        if not rr:
            return sp.csc_matrix((n_rows, len(recs)))
        return sp.csc_matrix((np.concatenate(vv), (np.concatenate(rr), np.concatenate(cc))), shape=(n_rows, len(recs)))

    det = point_by_record("detected", lambda j: np.ones(len(recs[j]["detected"])))
    mis = point_by_record("missed", lambda j: np.ones(len(recs[j]["missed"])))
    n_det = (incid @ det).toarray()  # (groups, records)
    n_mis = (incid @ mis).toarray()
    after = times[None, :] > t_img[:, None]
    if rule == "llr":
        per = [record_llr(r) for r in recs]  # (detected, missed) ratios, once per record
        llr = (incid @ point_by_record("detected", lambda j: per[j][0])).toarray() + \
            (incid @ point_by_record("missed", lambda j: per[j][1])).toarray()
        seen = (llr >= min_llr) & after
        missed = (llr <= -min_llr) & (n_mis >= min_missed) & after
    else:
        seen = (n_det >= 1) & after
        missed = (n_det == 0) & (n_mis >= min_missed) & after
    tau = times[None, :] - t_img[:, None]
    lo = np.where(seen, tau, 0.0).max(axis=1)
    hi = np.where(missed & (tau > lo[:, None]), tau, np.inf).min(axis=1)
    looked = seen.any(axis=1) | missed.any(axis=1)
    bounds: dict[tuple[str, int], tuple[float, float]] = {}
    n_mod = int(mids.max()) + 1
    for g in np.flatnonzero(looked):
        bounds[(names[int(groups[g] // n_mod)], int(groups[g] % n_mod))] = (float(lo[g]), float(hi[g]))
    stats = {"records": len(recs), "masks_looked_at": int(looked.sum()),
             "seen_then_missed": int((looked & np.isfinite(hi) & (lo > 0)).sum()),
             "missed_at_first_look": int((looked & np.isfinite(hi) & (lo == 0)).sum()),
             "still_seen": int((looked & ~np.isfinite(hi)).sum()), "rule": rule,
             **({"min_llr": float(min_llr)} if rule == "llr" else {}), "min_missed": int(min_missed),
             "min_inside": float(min_inside), "object_points": int(object_point.sum()), "points": int(obs.num_points)}
    return MaskBounds(bounds, n_masks, len(groups), stats)


def run_adapt(checkpoint: str | Path, map_dir: str | Path, dataset: str | Path, logs: Sequence[str | Path],
              out: str | Path, cfg: dict[str, Any] | None = None, min_missed: int = 2, min_inside: float = 0.5,
              rule: str = "llr", min_llr: float = MIN_LLR, device: str | None = None,
              progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Bounds from the map's evidence, then ``persistence.vis.adapt``; returns a summary."""
    from presist.mapping.dataset import load
    from presist.mapping.persistent_map import PersistentMap
    from presist.mapping.priors_vis import _rgb, checkpoint_id, store_entry
    from presist.persistence.vis.adapt import Bounds, adapt
    from presist.persistence.vis.card import card_of, describe, model_card
    from presist.persistence.vis.infer import VisPredictor

    t0 = time.perf_counter()
    ds = load(dataset, tracks=False)  # the ground truth is never opened
    pmap = PersistentMap.load(map_dir)
    mb = evidence_bounds(pmap, ds, logs, min_missed, min_inside, log, rule=rule, min_llr=min_llr)
    log(f"vis adapt: {len(mb.bounds)} of {mb.masks} map masks looked at by {mb.stats.get('records', 0)} queries: "
        f"{mb.stats.get('seen_then_missed', 0)} seen then missed, {mb.stats.get('missed_at_first_look', 0)} missed "
        f"at the first look, {mb.stats.get('still_seen', 0)} still seen (right-censored)")
    pred = VisPredictor(checkpoint, device="cpu")
    images, bounds = [], []
    names = sorted({n for n, _ in mb.bounds} | {im.name for im in ds.by_role("map")
                                                  if ds.mask_path(im.name) is not None})
    for name in names:
        inst = ds.instances(name)
        if not inst:
            continue
        ids = np.array(sorted(inst), dtype=np.int64)
        labels = ds.load_mask(name)
        im = pred.prepare(name, _rgb(ds, name), labels, ids)
        lo = np.zeros(len(ids))
        hi = np.full(len(ids), np.inf)
        has = np.zeros(len(ids), dtype=bool)
        for j, m in enumerate(ids.tolist()):
            b = mb.bounds.get((name, m))
            if b is not None:
                lo[j], hi[j], has[j] = b[0], b[1], True
        images.append(im)
        bounds.append(Bounds(lo, hi, has))
    base_card = card_of(pred.doc)
    sources = list(base_card.get("labels", {}))
    stores = [*base_card.get("stores", []), store_entry(ds, "adapt")]
    from presist.reloc.evidence.log import log_id

    adapted = {"base_checkpoint": str(Path(checkpoint).resolve()), "base_id": checkpoint_id(checkpoint),
               "base_summary": base_card.get("summary") or describe(base_card), "map": str(Path(map_dir).resolve()),
               "evidence": [{"path": str(Path(p).resolve()), "log_id": log_id(p)} for p in logs],
               "masks_interval": mb.n_interval, "masks_right": mb.n_right, "bounds": mb.stats}
    card = model_card(sources, stores, base_card.get("backbone_weights_sha1"), adapted=adapted)
    card["summary"] = describe(card)
    res = adapt(checkpoint, images, bounds, out, cfg, device=device, progress=progress, log=log, card=card,
                provenance={"map": adapted["map"], "dataset": str(ds.root.resolve()), "evidence": adapted["evidence"]})
    kept = res.history[res.best_epoch] if res.history else {}
    return {"out": str(res.path), "epochs_run": res.epochs_run, "best_epoch": res.best_epoch,
            "val_loss": kept.get("val_loss"), "val_loss_base": res.history[0]["val_loss"] if res.history else None,
            "masks_interval": mb.n_interval, "masks_right": mb.n_right, "masks": mb.masks, "card": card["summary"],
            "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------ CLI


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """The ``adapt`` action under ``presist vis``."""
    a = sub.add_parser("adapt", help="fine-tune a checkpoint on what a deployed map observed (censored lives; no truth)",
                       description="Fine-tune a PreSIST-Vis checkpoint on the censored lifetimes a deployed map observed: each masked object seen until t1 and missed from t2 (right-censored when still seen). No ground truth is read.")
    a.add_argument("checkpoint", metavar="CKPT", help="the base PreSIST-Vis checkpoint")
    a.add_argument("map_dir", metavar="MAPDIR", help="the deployed map (presist map / attach)")
    a.add_argument("dataset", metavar="DATASET", help="its dataset (map images and instance masks; tracks.jsonl is never read)")
    a.add_argument("--evidence", nargs="+", required=True, metavar="LOG",
                   help="evidence log(s) of the map (presist localize MAPDIR DATASET --update --evidence LOG)")
    a.add_argument("--out", required=True, metavar="CKPT2", help="adapted checkpoint; CKPT2.train-state makes a rerun resume")
    a.add_argument("--min-inside", type=float, default=0.5, metavar="F",
                   help="an object's points are inside some instance mask in at least this share of their map "
                        "observations (default 0.5; background points seen through a mask's edge are not)")
    a.add_argument("--rule", choices=RULES, default="llr",
                   help="when a query sees or misses an object: llr (default) = the summed log-likelihood ratio of "
                        "its points' outcomes under the detection model is >= --min-llr (seen) or <= minus that "
                        "(missed); count = one detected point sees it, none detected misses it")
    a.add_argument("--min-llr", type=float, default=MIN_LLR, metavar="X",
                   help=f"evidence a query needs to see or miss an object, rule llr (default {MIN_LLR:g}: a "
                        "likelihood ratio of about 150 : 1)")
    a.add_argument("--min-missed", type=int, default=2, metavar="N",
                   help="a query misses an object only when at least N of its points were searched and missed "
                        "(and, rule count, none was detected; default 2)")
    from presist.persistence.vis.adapt import AdaptConfig

    d = AdaptConfig()
    o = a.add_argument_group("fine-tuning")
    o.add_argument("--epochs", type=int, help=f"default {d.epochs}")
    o.add_argument("--lr", type=float, help=f"default {d.lr:g}")
    o.add_argument("--anchor", type=float, help=f"weight of the distance to the base model's predictions (default {d.anchor:g})")
    o.add_argument("--patience", type=int, help=f"default {d.patience}")
    o.add_argument("--val-fraction", type=float, help=f"images held out, in contiguous blocks (default {d.val_fraction:g})")
    o.add_argument("--select", choices=("loss", "last"), help="the epoch kept (default loss: the lowest validation loss)")
    o.add_argument("--seed", type=int, help="seed of the sampling (a run is repeatable)")
    a.add_argument("--device", help="torch device (default: cuda when present, else cpu)")
    a.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (1: fastest on a busy machine)")
    a.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")
    return a


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``python -m presist.reloc.vis_adapt`` takes the adapt action's arguments directly."""
    sub = parser.add_subparsers(dest="vis_command", metavar="ACTION", required=True)
    add_parser(sub)


def run(args: argparse.Namespace) -> int:
    from presist.mapping.dataset import DatasetError
    from presist.mapping.persistent_map import MapError
    from presist.persistence.vis.model import VisError
    from presist.reloc.evidence.model import EvidenceError

    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    cfg = {k: getattr(args, k) for k in ("epochs", "lr", "anchor", "patience", "val_fraction", "select", "seed")
           if getattr(args, k, None) is not None}
    try:
        info = run_adapt(args.checkpoint, args.map_dir, args.dataset, args.evidence, args.out, cfg,
                         min_missed=args.min_missed, min_inside=args.min_inside, rule=args.rule,
                         min_llr=args.min_llr, device=args.device,
                         progress=not args.no_progress)
    except (VisError, DatasetError, MapError, EvidenceError, ValueError, OSError) as e:
        print(f"presist vis adapt: error: {e}", file=sys.stderr)
        return 2
    print(f"presist vis adapt: {info['out']}: kept epoch {info['best_epoch']}/{info['epochs_run']} "
          f"(val loss {info['val_loss']:.4f}, base {info['val_loss_base']:.4f}); {info['masks_interval']} interval- and "
          f"{info['masks_right']} right-censored masks of {info['masks']}; {info['seconds']:.1f} s")
    print(f"presist vis adapt: model: {info['card']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.stage_cli import stage_main

    return stage_main(sys.modules[__name__], "vis", ["adapt", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
