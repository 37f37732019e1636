"""The archive of a compacted map: the points that left the active map, with everything needed to
bring them back (``presist compact --restore``).

```
MAPDIR/archive.npz   format "presist-archive", version 1; per retired point (rows aligned):
  point_ids, xyz, q25, q75, votes, color, the FilterBank arrays (k, lam, t0, log_lik, log_ratio,
  last_time, n_obs), descriptors (when the map has them), the COLMAP track (track_offsets into
  track_image_ids / track_point2D_idx), retired_at (the time the survival was judged at),
  retired_survival (the survival then) and retired_below (the threshold it fell below)
```
Written by ``PersistentMap.save`` beside the model when the map has one, so a map and its archive
are renamed into place together; every map derived from it (``extend``, ``update``, ``compact``)
carries it on. Nothing here imports the map format (``mapping.persistent_map`` imports this).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from presist.persistence.filter import FilterBank

FORMAT = "presist-archive"
VERSION = 1
FILENAME = "archive.npz"


class ArchiveError(ValueError):
    pass


@dataclass
class PointArchive:
    """Retired points, one row each (the per-point arrays of a map plus their COLMAP tracks)."""

    point_ids: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (N, 3) float64
    q25: np.ndarray  # (N,) float64
    q75: np.ndarray
    votes: np.ndarray  # (N,) int32
    color: np.ndarray  # (N, 3) uint8
    bank: FilterBank  # the filters as they were when the points retired
    descriptors: np.ndarray | None  # (N, D) rows of the map's descriptors; None: the map has none
    track_offsets: np.ndarray  # (N + 1,) int64: point i's track is rows [off[i], off[i+1]) of the two below
    track_image_ids: np.ndarray  # (M,) int64 COLMAP image ids
    track_point2D_idx: np.ndarray  # (M,) int64
    retired_at: np.ndarray  # (N,) float64 seconds: the time their survival was judged at
    retired_survival: np.ndarray  # (N,) float64
    retired_below: np.ndarray  # (N,) float64: the threshold

    def __len__(self) -> int:
        return int(len(self.point_ids))

    @classmethod
    def empty(cls, descriptor_dim: int | None, descriptor_dtype: np.dtype | None = None) -> PointArchive:
        desc = None if descriptor_dim is None else np.zeros((0, descriptor_dim), descriptor_dtype or np.uint8)
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), z, z.copy(), np.zeros(0, np.int32), np.zeros((0, 3), np.uint8),
                   FilterBank(np.zeros(0) + 1.0, np.zeros(0) + 1.0, np.zeros(0)), desc, np.zeros(1, np.int64),
                   np.zeros(0, np.int64), np.zeros(0, np.int64), z.copy(), z.copy(), z.copy())

    def track(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(image ids, point2D indices) of archived row ``row``'s COLMAP track."""
        a, b = int(self.track_offsets[row]), int(self.track_offsets[row + 1])
        return self.track_image_ids[a:b], self.track_point2D_idx[a:b]

    def take(self, rows: np.ndarray) -> PointArchive:
        """The archived rows ``rows`` (in that order) as an archive of their own."""
        rows = np.asarray(rows, dtype=np.int64)
        parts = [self.track(int(r)) for r in rows]
        lens = np.array([len(p[0]) for p in parts], dtype=np.int64)
        return PointArchive(
            self.point_ids[rows], self.xyz[rows], self.q25[rows], self.q75[rows], self.votes[rows], self.color[rows],
            self.bank.subset(rows), None if self.descriptors is None else self.descriptors[rows],
            np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
            np.concatenate([p[0] for p in parts] or [np.zeros(0, np.int64)]).astype(np.int64),
            np.concatenate([p[1] for p in parts] or [np.zeros(0, np.int64)]).astype(np.int64),
            self.retired_at[rows], self.retired_survival[rows], self.retired_below[rows])

    def without(self, rows: np.ndarray) -> PointArchive:
        keep = np.ones(len(self), dtype=bool)
        keep[np.asarray(rows, dtype=np.int64)] = False
        return self.take(np.flatnonzero(keep))

    @staticmethod
    def concat(a: PointArchive, b: PointArchive) -> PointArchive:
        if (a.descriptors is None) != (b.descriptors is None):
            raise ArchiveError("cannot join an archive with descriptors and one without")
        overlap = np.intersect1d(a.point_ids, b.point_ids)
        if overlap.size:
            raise ArchiveError(f"point id(s) archived twice, e.g. {overlap[:5].tolist()}")
        return PointArchive(
            np.concatenate([a.point_ids, b.point_ids]), np.concatenate([a.xyz, b.xyz]),
            np.concatenate([a.q25, b.q25]), np.concatenate([a.q75, b.q75]), np.concatenate([a.votes, b.votes]),
            np.concatenate([a.color, b.color]), FilterBank.concat([a.bank, b.bank]),
            None if a.descriptors is None else np.concatenate([a.descriptors, b.descriptors]),
            np.concatenate([a.track_offsets, b.track_offsets[1:] + a.track_offsets[-1]]),
            np.concatenate([a.track_image_ids, b.track_image_ids]),
            np.concatenate([a.track_point2D_idx, b.track_point2D_idx]),
            np.concatenate([a.retired_at, b.retired_at]), np.concatenate([a.retired_survival, b.retired_survival]),
            np.concatenate([a.retired_below, b.retired_below]))

    def rows_of(self, point_ids: np.ndarray | list[int]) -> np.ndarray:
        """Archive rows of ``point_ids``; an id that is not archived is an ArchiveError naming it."""
        ids = np.asarray(point_ids, dtype=np.int64).reshape(-1)
        pos = {int(p): i for i, p in enumerate(self.point_ids.tolist())}
        missing = [int(i) for i in ids if int(i) not in pos]
        if missing:
            raise ArchiveError(f"{len(missing)} point id(s) are not in the archive, e.g. {missing[:5]}")
        return np.array([pos[int(i)] for i in ids], dtype=np.int64)

    # ------------------------------------------------------------------ io
    def save(self, path: str | os.PathLike) -> None:
        """Write the archive as a plain .npz (no pickle). The map's save makes it atomic."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("bank", "descriptors")}
        if self.descriptors is not None:
            arrays["descriptors"] = np.ascontiguousarray(self.descriptors)
        np.savez(Path(path), format=np.array(FORMAT), version=np.array(VERSION), **arrays,
                 **{f"filter_{k}": v for k, v in self.bank.to_arrays().items()})

    @classmethod
    def load(cls, path: str | os.PathLike) -> PointArchive:
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError) as e:
            raise ArchiveError(f"{p}: not a readable archive ({e})") from None
        if str(data.get("format", "")) != FORMAT or int(data.get("version", -1)) != VERSION:
            raise ArchiveError(f"{p}: not a presist archive version {VERSION} "
                               f"(format {data.get('format')!r}, version {data.get('version')!r})")
        need = [f.name for f in fields(cls) if f.name not in ("bank", "descriptors")]
        missing = [k for k in need if k not in data]
        if missing:
            raise ArchiveError(f"{p}: missing arrays {missing}")
        bank = FilterBank.from_arrays({k[len("filter_"):]: v for k, v in data.items() if k.startswith("filter_")},
                                      source=str(p))
        out = cls(**{k: data[k] for k in need}, bank=bank, descriptors=data.get("descriptors"))
        n = len(out)
        for name in ("xyz", "q25", "q75", "votes", "color", "retired_at", "retired_survival", "retired_below"):
            if len(getattr(out, name)) != n:
                raise ArchiveError(f"{p}: {name} has {len(getattr(out, name))} rows, point_ids has {n}")
        if len(bank) != n or (out.descriptors is not None and len(out.descriptors) != n) or len(out.track_offsets) != n + 1:
            raise ArchiveError(f"{p}: the filters, descriptors or track offsets do not match {n} points")
        return out
