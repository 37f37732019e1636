"""A dataset's sessions as SLAM walks through one long-term smoother, for each way of gating.

The frames (every session the map was not built from, in time order, by default) go through one
:class:`~.smoother.GatedSmoother` over all days, so a landmark's filter and factors carry from one
day to the next. Each frame gives the smoother its odometry (:mod:`.odometry`), the front-end's
observations (:mod:`.frontend`, computed once and shared by every variant) and the PnP pose as
initial estimate. The variants differ only in the survival model the gate reads (:data:`VARIANTS`):

* ``all``: no gate, every landmark's factors kept forever (what a SLAM back-end does today);
* ``prior``: the map's filters as built (its prior source and map-time evidence), no new evidence;
* ``evidence``: the same filters, with each frame's detections and misses folded in after its
  update (``reloc.evidence.query_evidence``, the map's detection model, on the smoother's pose);
* ``truth``: the ground-truth gate, a landmark leaves exactly when its object does (tracks.jsonl;
  labelled ground truth, the bound, never a method);
* ``*-scale``: the same survival, noise scaling instead of removal (``SmootherConfig.gate``);
* ``*-freeze``: the same survival, a gated landmark keeps its old factors and takes no new ones.

Only ``truth`` reads ground truth; the errors (:mod:`.trajectory`) read it to measure.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .frontend import FrameObservations
from .smoother import Frame, FrameUpdate, GatedSmoother, PoseFactor, SlamError, SmootherConfig
from .trajectory import frame_errors

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap
    from presist.mapping.visibility import MapViews
    from presist.reloc.evidence import DetectionModel, PointTruth


@dataclass(frozen=True)
class Variant:
    name: str
    survival: str  # none | prior | evidence | truth
    gate: str  # SmootherConfig.gate
    label: str


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("all", "none", "none", "all landmarks kept (no gate)"),
    Variant("prior", "prior", "remove", "gated by the map's prior filters"),
    Variant("evidence", "evidence", "remove", "gated by the filters + the evidence loop"),
    Variant("truth", "truth", "remove", "ground-truth gate: removed when the object leaves (bound, not a method)"),
    Variant("prior-scale", "prior", "scale", "noise scaled by the prior survival"),
    Variant("evidence-scale", "evidence", "scale", "noise scaled by the survival with evidence"),
    Variant("prior-freeze", "prior", "freeze", "prior gate, old factors kept (no new observations)"),
    Variant("evidence-freeze", "evidence", "freeze", "evidence gate, old factors kept (no new observations)"),
    Variant("truth-freeze", "truth", "freeze", "ground-truth gate, old factors kept (bound of freeze)"),
)}


@dataclass
class WalkRun:
    """One variant over the frames: online poses (right after each frame's update), the final
    smoothed poses, their errors, and the per-frame costs."""

    variant: Variant
    names: list[str]
    times: np.ndarray
    online: list[np.ndarray]
    final: np.ndarray  # (F, 3, 4)
    t_err_online: np.ndarray  # (F,) m, NaN without truth
    r_err_online: np.ndarray
    t_err_final: np.ndarray
    r_err_final: np.ndarray
    updates: list[FrameUpdate]
    update_cpu_s: np.ndarray  # (F,) CPU seconds of each update (all threads)
    evidence_s: np.ndarray  # (F,) wall seconds of the evidence step (0 without)
    counts: dict[str, int] = field(default_factory=dict)


def survival_model(pmap: PersistentMap, variant: Variant, truth: PointTruth | None) -> Any:
    if variant.survival == "none":
        return None
    if variant.survival == "truth":
        if truth is None:
            raise SlamError(f"variant {variant.name!r} is the ground-truth gate: it needs the dataset's tracks.jsonl")
        from presist.reloc.evidence import ExistenceBank

        return ExistenceBank(truth)
    if variant.survival in ("prior", "evidence"):
        return pmap.bank  # the smoother works on a copy
    raise SlamError(f"variant {variant.name!r}: unknown survival source {variant.survival!r}")


def run_walks(pmap: PersistentMap, frames: Sequence[FrameObservations],
              factors: Sequence[tuple[PoseFactor | None, PoseFactor | None]], variant: Variant,
              smoother: SmootherConfig | dict[str, Any] | None = None, truth: PointTruth | None = None,
              model: DetectionModel | None = None, views: MapViews | None = None,
              progress: Callable[[int, int], None] | None = None) -> WalkRun:
    """Run ``variant`` over ``frames`` (run order) with their (odometry, prior) ``factors``."""
    conf = SmootherConfig.from_dict({**SmootherConfig.from_dict(smoother).to_dict(), "gate": variant.gate})
    sm = GatedSmoother(pmap.xyz, survival_model(pmap, variant, truth), conf)
    with_evidence = variant.survival == "evidence"
    map_desc = None
    if with_evidence:
        from presist.mapping.visibility import map_views
        from presist.reloc.evidence import DetectionModel

        model = model if model is not None else DetectionModel.of_map(pmap)
        views = views if views is not None else map_views(pmap.reconstruction, pmap.point_ids)
        map_desc = pmap.unit_descriptors()
        if model.detector != "inlier" and map_desc is None:
            raise SlamError(f"the {model.detector} detector needs the map's descriptors; map {pmap.root} has none")
    updates: list[FrameUpdate] = []
    cpu = np.zeros(len(frames))
    ev_s = np.zeros(len(frames))
    n_obs = 0
    for k, (fo, (odo, prior)) in enumerate(zip(frames, factors)):
        c0 = time.process_time()
        u = sm.update(Frame(float(fo.image.time), fo.rows, fo.uv, fo.K, odo, prior, fo.cam_from_map))
        cpu[k] = time.process_time() - c0
        updates.append(u)
        if with_evidence and fo.localized:
            from presist.reloc.evidence import query_evidence

            t0 = time.perf_counter()
            ev = query_evidence(pmap, views, u.cam_from_world, fo.K, fo.dist, fo.size, fo.rows, model,
                                kp=fo.keypoints, qdesc=fo.descriptors, map_desc=map_desc,
                                inlier_kp=fo.inlier_keypoints)
            sm.observe(ev.rows, ev.detected, float(fo.image.time), ev.p_miss, ev.p_false)
            ev_s[k] = time.perf_counter() - t0
            n_obs += int(ev.rows.size)
        if progress is not None:
            progress(k, len(frames))
    final = sm.poses()
    gt = [fo.image.cam_from_world for fo in frames]
    online = [u.cam_from_world for u in updates]
    te_o, re_o = frame_errors(online, gt, pmap.sim3)
    te_f, re_f = frame_errors(list(final), gt, pmap.sim3)
    counts = {key: int(sum(getattr(u, key) for u in updates))
              for key in ("n_observations", "n_factors", "n_gated", "n_new", "n_readded", "n_removed", "n_reweighted")}
    counts["n_active_end"] = int(updates[-1].n_active) if updates else 0
    counts["evidence_observations"] = n_obs
    return WalkRun(variant, [fo.image.name for fo in frames], np.array([fo.image.time for fo in frames], dtype=np.float64),
                   online, final, te_o, re_o, te_f, re_f, updates, cpu, ev_s, counts)


def default_sessions(pmap: PersistentMap, ds: Dataset) -> list[str]:
    """The sessions none of whose images built the map (the walks after it), in dataset order."""
    in_map = {im.name for im in pmap.reconstruction.images.values()}
    return [s for s in ds.sessions if not any(im.name in in_map for im in ds.images if im.session == s)]


def walk_images(pmap: PersistentMap, ds: Dataset, sessions: Sequence[str] | None = None) -> list[Any]:
    """The images of ``sessions`` (default :func:`default_sessions`) in time order."""
    chosen = list(sessions) if sessions else default_sessions(pmap, ds)
    unknown = [s for s in chosen if s not in ds.sessions]
    if unknown:
        raise SlamError(f"sessions {unknown} are not in {ds.root / 'images.jsonl'} (it has {ds.sessions})")
    ims = sorted((im for im in ds.images if im.session in set(chosen)), key=lambda im: (im.time, im.name))
    if not ims:
        raise SlamError(f"{ds.root}: no frames to run: every session built the map; name the walks with --sessions")
    return ims
