"""Retire the points that have probably gone: ``presist compact MAPDIR --out NEWMAP [--below S] [--at TIME]``.

Points whose survival at TIME (the filters' posterior, ``FilterBank.predict_clamped``; default: the
map's newest observation) is below S (default 0.05) leave the active map: out of the per-point
arrays, the descriptors and the COLMAP model. Nothing is lost: they go to NEWMAP's archive
(``mapping.archive``: ids, xyz, priors, filters, descriptors, COLMAP tracks, when and why), which
every later map made from NEWMAP carries on, and ``--restore IDS`` brings archived points back with
their ids, tracks and filters (a wrong retirement undone; their filters resume from where they
were). Points keep their ids; MAPDIR is only read; NEWMAP is written atomically with its archive.
"""
from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
import numpy as np

from presist.mapping.archive import ArchiveError, PointArchive
from presist.mapping.extend import MaintainedMap, newest_observation

DEFAULT_BELOW = 0.05


class CompactError(ValueError):
    pass


def _new_root(pmap: MaintainedMap, out: str | os.PathLike) -> Path:
    out = Path(out)
    if pmap.root is not None and out.resolve() == Path(pmap.root).resolve():
        raise CompactError(f"--out {out}: must be a new folder; MAPDIR stays as it is")
    return out


def _archive_rows(pmap: MaintainedMap, rows: np.ndarray, at: float, survival: np.ndarray, below: float) -> PointArchive:
    rec = pmap.reconstruction
    ids = pmap.point_ids[rows]
    img, p2d, lens, color = [], [], [], []
    for pid in ids.tolist():
        p = rec.points3D[int(pid)]
        els = p.track.elements
        img.extend(int(e.image_id) for e in els)
        p2d.extend(int(e.point2D_idx) for e in els)
        lens.append(len(els))
        color.append(np.asarray(p.color, dtype=np.uint8))
    return PointArchive(
        point_ids=ids.astype(np.int64), xyz=np.asarray(pmap.xyz[rows], dtype=np.float64),
        q25=np.asarray(pmap.q25[rows], dtype=np.float64), q75=np.asarray(pmap.q75[rows], dtype=np.float64),
        votes=np.asarray(pmap.votes[rows], dtype=np.int32), color=np.asarray(color, dtype=np.uint8).reshape(-1, 3),
        bank=pmap.bank.subset(rows), descriptors=None if pmap.descriptors is None else pmap.descriptors[rows],
        track_offsets=np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
        track_image_ids=np.asarray(img, dtype=np.int64), track_point2D_idx=np.asarray(p2d, dtype=np.int64),
        retired_at=np.full(len(rows), float(at)), retired_survival=np.asarray(survival[rows], dtype=np.float64),
        retired_below=np.full(len(rows), float(below)))


def _next_point_id(pmap: MaintainedMap, archive: PointArchive | None) -> int:
    ids = [int(pmap.meta.get("next_point_id", 0)), int(np.max(pmap.point_ids, initial=0)) + 1]
    if archive is not None:
        ids.append(int(np.max(archive.point_ids, initial=0)) + 1)
    return max(ids)


def compact_map(pmap: MaintainedMap, out: str | os.PathLike, below: float = DEFAULT_BELOW, at: float | None = None,
                restore: Sequence[int] | None = None, log: Callable[[str], None] = print) -> MaintainedMap:
    """NEWMAP ``out`` without the points whose survival at ``at`` is below ``below`` (archived), or,
    with ``restore``, with those archived ids back in the active map. Returns the new map (saved)."""
    import pycolmap

    out = _new_root(pmap, out)
    if restore is not None:
        return restore_points(pmap, out, restore, log)
    if not 0.0 < below < 1.0:
        raise CompactError(f"--below: a survival threshold in (0, 1), got {below}")
    t_start = time.perf_counter()
    at = newest_observation(pmap) if at is None else float(at)
    if not np.isfinite(at):
        raise CompactError(f"--at: need a finite time in seconds, got {at}")
    survival = np.asarray(pmap.bank.predict_clamped(at), dtype=np.float64)
    retire = np.flatnonzero(survival < below)
    keep = np.flatnonzero(survival >= below)
    new = _archive_rows(pmap, retire, at, survival, below)
    old = pmap.archive
    if old is None:
        archive = new
    else:
        try:
            archive = PointArchive.concat(old, new)
        except ArchiveError as e:
            raise CompactError(f"{pmap.root}: {e}") from None
    rec = pycolmap.Reconstruction(pmap.reconstruction)
    for pid in pmap.point_ids[retire].tolist():
        rec.delete_point3D(int(pid))
    bank = pmap.bank.subset(keep)
    meta = dict(pmap.meta)
    info = {"at": at, "below": float(below), "retired": int(retire.size), "kept": int(keep.size),
            "archived_total": len(archive), "seconds": time.perf_counter() - t_start}
    meta["compactions"] = [*meta.get("compactions", []), info]
    meta["next_point_id"] = _next_point_id(pmap, archive)
    counts = dict(meta.get("counts", {}))
    counts.update(points=int(keep.size), archived_points=len(archive))
    meta["counts"] = counts
    newmap = replace(
        pmap, root=out, reconstruction=rec, point_ids=pmap.point_ids[keep], xyz=pmap.xyz[keep], q25=pmap.q25[keep],
        q75=pmap.q75[keep], k=bank.k, lam=bank.lam, t0=bank.t0, votes=pmap.votes[keep], bank=bank,
        descriptors=None if pmap.descriptors is None else pmap.descriptors[keep], meta=meta, archive=archive)
    newmap.save(out)
    log(f"compact: {retire.size} of {len(pmap.point_ids)} points below survival {below:g} at t={at:g} s archived "
        f"({len(archive)} in the archive), {keep.size} active -> {out}")
    return newmap


def restore_points(pmap: MaintainedMap, out: str | os.PathLike, ids: Sequence[int],
                   log: Callable[[str], None] = print) -> MaintainedMap:
    """NEWMAP ``out`` with the archived points ``ids`` active again (ids, xyz, priors, filters,
    descriptors and the track elements whose image and keypoint are still free)."""
    import pycolmap

    from presist.persistence.filter import FilterBank

    out = _new_root(pmap, out)
    ids_a = np.unique(np.asarray(list(ids), dtype=np.int64))
    if ids_a.size == 0:
        raise CompactError("--restore: give one or more point ids")
    if pmap.archive is None or len(pmap.archive) == 0:
        raise CompactError(f"{pmap.root}: the map has no archive (it was never compacted): nothing to restore")
    active = np.intersect1d(ids_a, pmap.point_ids)
    if active.size:
        raise CompactError(f"--restore: point id(s) already in the active map, e.g. {active[:5].tolist()}")
    try:
        rows = pmap.archive.rows_of(ids_a)
    except ArchiveError as e:
        raise CompactError(f"{pmap.root}: {e}") from None
    back = pmap.archive.take(rows)
    rec = pycolmap.Reconstruction(pmap.reconstruction)
    dropped = 0
    for r in range(len(back)):
        img, p2d = back.track(r)
        els = []
        for i, k in zip(img.tolist(), p2d.tolist()):
            if rec.exists_image(i) and k < rec.images[i].num_points2D() and not rec.images[i].points2D[k].has_point3D():
                els.append(pycolmap.TrackElement(i, k))
            else:
                dropped += 1
        rec.add_point3D_with_id(int(back.point_ids[r]), pycolmap.Point3D(
            xyz=back.xyz[r], color=back.color[r], track=pycolmap.Track(els)))
    bank = FilterBank.concat([pmap.bank, back.bank])
    if (pmap.descriptors is None) != (back.descriptors is None):
        raise CompactError(f"{pmap.root}: the archive's descriptors do not match the map's")
    meta = dict(pmap.meta)
    meta["restored"] = [*meta.get("restored", []), {"ids": ids_a.tolist(), "track_elements_dropped": dropped}]
    counts = dict(meta.get("counts", {}))
    counts.update(points=len(pmap.point_ids) + len(back), archived_points=len(pmap.archive) - len(back))
    meta["counts"] = counts
    newmap = replace(
        pmap, root=out, reconstruction=rec, point_ids=np.concatenate([pmap.point_ids, back.point_ids]),
        xyz=np.concatenate([pmap.xyz, back.xyz]), q25=np.concatenate([pmap.q25, back.q25]),
        q75=np.concatenate([pmap.q75, back.q75]), k=bank.k, lam=bank.lam, t0=bank.t0,
        votes=np.concatenate([pmap.votes, back.votes]).astype(np.int32), bank=bank,
        descriptors=None if pmap.descriptors is None else np.concatenate([pmap.descriptors, back.descriptors]),
        meta=meta, archive=pmap.archive.without(rows))
    newmap.save(out)
    log(f"compact: restored {len(back)} archived point(s) ({dropped} track elements no longer free) -> {out}")
    return newmap


def parse_ids(text: str) -> list[int]:
    """'1,2 3' or '@FILE' (ids separated by commas, spaces or lines) -> ints; errors say which token."""
    if text.startswith("@"):
        text = Path(text[1:]).read_text()
    out = []
    for tok in text.replace(",", " ").split():
        try:
            out.append(int(tok))
        except ValueError:
            raise CompactError(f"--restore: {tok!r} is not a point id (give ids like 12,15,99 or @FILE)") from None
    return out

