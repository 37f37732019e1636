"""The persistence-aware map on disk and in memory.

```
MAPDIR/
  map.json          {"format": "presist-map", "version": 1, dataset, priors, sim3, timings, counts, config, ...}
  sparse/           COLMAP model (Reconstruction.write; opens in COLMAP)
  persistence.npz   format, version, then per point: point_ids, xyz, q25, q75, votes + the
                    FilterBank arrays (k, lam, t0, log_lik, log_ratio, last_time, n_obs)
  descriptors.npy   (N, 128) uint8 per-point descriptors, rows aligned with point_ids; optional
                    for maps made by `presist attach` without --database/--hloc-features
  archive.npz       (compacted maps) the retired points, to restore them (mapping.archive)
  descriptor_index.faiss + .json   the matcher's HNSW graph over the descriptors (a compacted
                    map's: the map's rows, then the archive's) and its fingerprint
                    (mapping.descriptor_index): built by save, opened by
                    PersistentMap.descriptor_index (memory-mapped), rebuilt once when missing/stale
```
Written into a temp dir beside MAPDIR and renamed into place, so a reader never sees
a half-written map.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from presist.mapping.archive import FILENAME as ARCHIVE_FILE
from presist.mapping.archive import PointArchive
from presist.mapping.sim3 import Sim3
from presist.persistence.filter import FilterBank

if TYPE_CHECKING:
    import pycolmap

    from presist.mapping.dataset import Dataset
    from presist.mapping.descriptor_index import DescriptorIndex, IndexConfig

FORMAT = "presist-map"
VERSION = 1


class MapError(ValueError):
    pass


@dataclass
class PersistentMap:
    root: Path
    reconstruction: pycolmap.Reconstruction
    point_ids: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (N, 3) float64, COLMAP map frame
    q25: np.ndarray  # (N,) float64 seconds
    q75: np.ndarray
    k: np.ndarray
    lam: np.ndarray
    t0: np.ndarray  # first observation time of each point
    votes: np.ndarray  # (N,) int32 mask observations that voted for the prior (0: background)
    bank: FilterBank
    descriptors: np.ndarray | None  # (N, 128) uint8, as mapping.features.extract_sift returns; None: none
    sim3: Sim3 | None = None  # gt_from_map
    meta: dict[str, Any] = field(default_factory=dict)
    archive: PointArchive | None = None  # retired points of a compacted map (mapping.compact)
    # Seconds PersistentMap.load took to read the map (None: made in memory); the descriptor index
    # is opened lazily and reports its own time (DescriptorIndex.time_s).
    load_s: float | None = field(default=None, compare=False, repr=False)

    def __len__(self) -> int:
        return int(len(self.point_ids))

    # ------------------------------------------------------------------ queries
    def rows_of(self, point3D_ids: np.ndarray | list[int]) -> np.ndarray:
        """Rows of the per-point arrays (and the bank) for COLMAP ``point3D_ids``: the one checked
        id → row lookup. An id that is not in the map is a :class:`MapError` naming it, never a
        neighbour's row."""
        ids = np.asarray(point3D_ids, dtype=np.int64).reshape(-1)
        order = self._id_order()
        pos = np.searchsorted(self.point_ids, ids, sorter=order)
        pos = np.minimum(pos, max(len(order) - 1, 0))
        rows = order[pos] if len(order) else np.zeros(0, dtype=np.int64)
        bad = (self.point_ids[rows] != ids) if len(order) else np.ones(len(ids), dtype=bool)
        if np.any(bad):
            missing = np.unique(ids[bad])
            raise MapError(f"{self.root}: {missing.size} point3D id(s) not in the map, e.g. {missing[:5].tolist()}")
        return rows.astype(np.int64)

    def _id_order(self) -> np.ndarray:
        # point_ids are kept in whatever order the map was built in; sort once, cached.
        cached = getattr(self, "_order_cache", None)
        if cached is None or cached[0] is not self.point_ids:
            cached = (self.point_ids, np.argsort(self.point_ids, kind="stable"))
            object.__setattr__(self, "_order_cache", cached)
        return cached[1]

    def unit_descriptors(self) -> np.ndarray | None:
        """The descriptors as unit-L2 float32 rows (what matching and the evidence loop's search
        compare), computed once per descriptor array and shared by every reader; None without."""
        if self.descriptors is None:
            return None
        cached = getattr(self, "_unit_cache", None)
        if cached is None or cached[0] is not self.descriptors:
            from presist.mapping.features import descriptors_to_float

            cached = (self.descriptors, descriptors_to_float(self.descriptors))
            object.__setattr__(self, "_unit_cache", cached)
        return cached[1]

    def _archived_descriptors(self) -> np.ndarray | None:
        """The archive's descriptors when the map has descriptors and a non-empty archive, else None."""
        arch = self.archive
        if self.descriptors is None or arch is None or arch.descriptors is None or len(arch) == 0:
            return None
        return arch.descriptors

    def archived_unit_descriptors(self) -> np.ndarray | None:
        """Unit-L2 float32 rows of a compacted map's retired points (its archive): the whole-map
        ratio test's references (``reloc.matching.MapMatcher``), the rows after the map's in
        :meth:`search_unit_descriptors`; None for a map never compacted."""
        from presist.mapping.features import descriptors_to_float

        ref = self._archived_descriptors()
        return None if ref is None else descriptors_to_float(ref)

    def search_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """(point ids, stored descriptors) of the rows the whole-map search holds: the map's, then a
        compacted map's archived points' (the ratio test's references, ``reloc.matching.MapMatcher``),
        in that order. Without an archive: the map's own arrays (the objects themselves)."""
        if self.descriptors is None:
            raise MapError(f"{self.root}: the map has no descriptors, so it has no descriptor index")
        ref = self._archived_descriptors()
        if ref is None:
            return self.point_ids, self.descriptors
        assert self.archive is not None
        return (np.concatenate([np.asarray(self.point_ids, np.int64), np.asarray(self.archive.point_ids, np.int64)]),
                np.concatenate([self.descriptors, ref]))

    def search_unit_descriptors(self) -> np.ndarray:
        """Unit-L2 float32 rows of :meth:`search_rows` (the map's :meth:`unit_descriptors`, then the
        archived ones): what the matcher's graph indexes, row for row."""
        unit = self.unit_descriptors()
        if unit is None:
            raise MapError(f"{self.root}: the map has no descriptors, so it has no descriptor index")
        ref = self.archived_unit_descriptors()
        return unit if ref is None else np.concatenate([unit, ref])

    def _index_key(self) -> tuple[Any, ...]:
        # What the held graph was made for: the arrays themselves (identity; the fingerprint catches
        # changes in place at save time) and the archive, whose rows follow the map's in the graph.
        return (self.descriptors, self.point_ids, self.archive)

    def _held_index(self, conf: IndexConfig) -> DescriptorIndex | None:
        cached = getattr(self, "_index_cache", None)
        if cached is None or cached[1] != conf or len(cached[0]) != 3:
            return None
        if not all(a is b for a, b in zip(cached[0], self._index_key())):
            return None
        return cached[2]

    def descriptor_index(self, conf: IndexConfig | dict[str, Any] | None = None, write_back: bool = True,
                         log: Callable[[str], None] | None = None) -> DescriptorIndex:
        """The HNSW graph the matcher searches (``mapping.descriptor_index``): over
        :meth:`search_unit_descriptors`, the map's rows and then, on a compacted map, its archived
        points' (the whole-map ratio test's references), so that a compacted map's first query
        builds nothing either. The one saved in MAPDIR (memory-mapped) when it is current, else
        rebuilt once (with a message on stderr, or through ``log``) and, with ``write_back``, saved
        into MAPDIR. Held per descriptor array and archive."""
        from presist.mapping import descriptor_index as di

        conf = di.IndexConfig.from_dict(conf)
        ids, desc = self.search_rows()
        held = self._held_index(conf)
        if held is not None:
            return held
        root = Path(self.root) if self.root is not None and (Path(self.root) / "map.json").is_file() else None
        # Only the folder this map was loaded from (or saved to) is its own: a graph is written back
        # there, never into another map that happens to sit at ``root`` (e.g. one a build replaces).
        own = root is not None and getattr(self, "_on_disk", None) == root
        idx = di.open_index(root, ids, desc, self.search_unit_descriptors, conf,
                            write_back=write_back and own, log=(log if log is not None else _stderr) if own else None)
        if not own and idx.source == "rebuilt":
            idx.source, idx.note = "built", None
        object.__setattr__(self, "_index_cache", (self._index_key(), conf, idx))
        return idx

    def _index_to_save(self, conf: IndexConfig) -> DescriptorIndex:
        """The graph save writes: the held one, or the one in MAPDIR, when either is for exactly these
        rows (:meth:`search_rows`: point ids and descriptors, the archive's after the map's;
        fingerprints compared, so arrays changed in place are caught); else a fresh build."""
        from presist.mapping import descriptor_index as di

        ids, desc = self.search_rows()
        fp = di.fingerprint(ids, desc)
        cached = getattr(self, "_index_cache", None)
        if cached is not None and cached[1] == conf and cached[2].fingerprint == fp:
            return cached[2]
        root = Path(self.root) if self.root is not None and (Path(self.root) / "map.json").is_file() else None
        # No write-back: ``root`` is the map being replaced (or another one), never the one being written.
        idx = di.open_index(root, ids, desc, self.search_unit_descriptors, conf,
                            write_back=False, log=None, fp=fp)
        if idx.source == "rebuilt":
            idx.source, idx.note = "built", None
        object.__setattr__(self, "_index_cache", (self._index_key(), conf, idx))
        return idx

    def survival_of(self, point3D_ids: np.ndarray | list[int], t: float) -> np.ndarray:
        """Posterior P(still there at ``t``) of the given point3D ids (unknown ids: MapError)."""
        return self.bank.predict_clamped(t, self.rows_of(point3D_ids))

    def observe(self, point3D_ids: np.ndarray | list[int], detected: Any, t: Any, p_miss: Any, p_false: Any) -> None:
        """Fold detector outputs for COLMAP ``point3D_ids`` into their filters (``FilterBank.update``:
        arguments broadcast over the ids; t must not precede a point's last observation; unknown
        ids are a MapError; a call that raises changes nothing)."""
        self.bank.update(self.rows_of(point3D_ids), detected, t, p_miss, p_false)

    def survival(self, t: float) -> np.ndarray:
        """Posterior P(point still there) at absolute time ``t`` for every point (bank.predict).

        A point last seen by the map after ``t`` is evaluated at that last sighting
        (it was seen then, so it was there at ``t``) instead of raising.
        """
        return self.bank.predict_clamped(t)

    def camera_ids(self) -> dict[str, int]:
        """Dataset camera id -> COLMAP camera id of the map's cameras."""
        return {k: int(v) for k, v in self.meta.get("cameras", {}).items()}

    def camera_for(self, camera_id: str) -> pycolmap.Camera | None:
        """The (possibly refined) pycolmap.Camera of a dataset camera id, or None if not in the map."""
        cid = self.camera_ids().get(str(camera_id))
        if cid is None or cid not in self.reconstruction.cameras:
            return None
        return self.reconstruction.cameras[cid]

    def opencv_intrinsics(self, camera_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(K 3x3, dist coeffs) in OpenCV pixel convention for a map camera, or None."""
        from presist.mapping.dataset import CAMERA_MODELS, Camera

        cam = self.camera_for(camera_id)
        if cam is None:
            return None
        model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        params = [float(v) for v in np.asarray(cam.params)]
        if model not in CAMERA_MODELS:
            raise MapError(f"map camera {camera_id!r} has model {model}, which has no OpenCV equivalent here")
        pp = (1, 2) if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else (2, 3)
        for i in pp:
            params[i] -= 0.5  # COLMAP pixel centres are at +0.5
        c = Camera(str(camera_id), model, int(cam.width), int(cam.height), params)
        return c.K(), c.dist_coeffs()

    # ------------------------------------------------------------------ maintenance
    def extend(self, dataset: Dataset | str | os.PathLike, session: str, out: str | os.PathLike,
               priors: str | os.PathLike | None = None, config: Any = None, **kw: Any) -> PersistentMap:
        """A new map at ``out``: this one with the map images of ``session`` registered into it, new
        points triangulated and the session's evidence about the old points in their filters
        (:func:`mapping.extend.extend_map`; this map is not changed)."""
        from presist.mapping.extend import extend_map

        return extend_map(self, dataset, session, out, priors=priors, config=config, **kw)

    def compact(self, out: str | os.PathLike, below: float = 0.05, at: float | None = None,
                restore: list[int] | None = None, **kw: Any) -> PersistentMap:
        """A new map at ``out`` without the points whose survival at ``at`` is below ``below`` (they go
        to its archive), or with the archived ``restore`` ids back (:func:`mapping.compact.compact_map`)."""
        from presist.mapping.compact import compact_map

        return compact_map(self, out, below=below, at=at, restore=restore, **kw)

    def image_poses(self) -> dict[str, np.ndarray]:
        """cam_from_map 3x4 of every registered map image, by name."""
        out = {}
        for im in self.reconstruction.images.values():
            if im.has_pose:
                out[im.name] = np.asarray(im.cam_from_world().matrix())
        return out

    # ------------------------------------------------------------------ io
    def save(self, root: str | os.PathLike | None = None,
             index: IndexConfig | dict[str, Any] | bool = True) -> Path:
        """Write the map to ``root`` (default: self.root) atomically: temp dir, then rename.

        ``index``: with descriptors, also write the matcher's HNSW graph over them
        (``mapping.descriptor_index``; True: the default settings, or an IndexConfig / dict; False:
        none, it is then built when a query first needs it). A graph held or saved for exactly
        these descriptors is written as it is, else it is built here (its time in map.json
        ``descriptor_index.build_s``)."""
        root = Path(root if root is not None else self.root)
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.", suffix=".tmp", dir=root.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
        try:
            (tmp / "sparse").mkdir()
            self.reconstruction.write(tmp / "sparse")
            arrays = self.bank.to_arrays()
            np.savez(
                tmp / "persistence.npz",
                format=np.array(FORMAT),
                version=np.array(VERSION),
                point_ids=np.asarray(self.point_ids, dtype=np.int64),
                xyz=np.asarray(self.xyz, dtype=np.float64),
                q25=np.asarray(self.q25, dtype=np.float64),
                q75=np.asarray(self.q75, dtype=np.float64),
                votes=np.asarray(self.votes, dtype=np.int32),
                **arrays,
            )
            meta = dict(self.meta)
            if self.descriptors is not None:  # attached maps may have none (pruning API only)
                np.save(tmp / "descriptors.npy", np.ascontiguousarray(self.descriptors))
                meta.pop("descriptor_index", None)
                if index is not False and len(self):
                    from presist.mapping import descriptor_index as di

                    conf = di.IndexConfig() if index is True else di.IndexConfig.from_dict(index)
                    t0 = time.perf_counter()
                    idx = self._index_to_save(conf)
                    di.write(tmp, idx)
                    meta["descriptor_index"] = {"file": di.INDEX_FILE, "m": conf.m,
                                                "ef_construction": conf.ef_construction,
                                                "build_s": idx.build_s, "reused": idx.source == "file",
                                                "time_s": time.perf_counter() - t0}
            if self.archive is not None:  # with the map, so that both are renamed into place together
                self.archive.save(tmp / ARCHIVE_FILE)
            meta.update(format=FORMAT, version=VERSION, num_points=len(self))
            meta["sim3"] = None if self.sim3 is None else self.sim3.to_json()
            (tmp / "map.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
            old = None
            if root.exists():
                old = root.parent / f".{root.name}.old-{os.getpid()}"
                if old.exists():
                    shutil.rmtree(old)
                os.replace(root, old)
            os.replace(tmp, root)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.root = root
        self.meta = json.loads((root / "map.json").read_text())
        object.__setattr__(self, "_on_disk", root)
        return root

    @classmethod
    def load(cls, root: str | os.PathLike) -> PersistentMap:
        import pycolmap

        t_load = time.perf_counter()
        root = Path(root)
        mj = root / "map.json"
        if not mj.is_file():
            raise MapError(f"{root}: not a presist map (no map.json); build one with `presist map`")
        try:
            meta = json.loads(mj.read_text())
        except json.JSONDecodeError as e:
            raise MapError(f"{mj}: not valid JSON ({e})") from None
        if meta.get("format") != FORMAT:
            raise MapError(f"{mj}: format {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("version") != VERSION:
            raise MapError(f"{mj}: map version {meta.get('version')!r}; this code reads version {VERSION} (rebuild the map)")
        for f in ("persistence.npz", "sparse"):
            if not (root / f).exists():
                raise MapError(f"{root}: missing {f} (incomplete map; rebuild with `presist map`)")
        with np.load(root / "persistence.npz", allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        need = ("point_ids", "xyz", "q25", "q75", "votes")
        missing = [k for k in need if k not in data]
        if missing:
            raise MapError(f"{root / 'persistence.npz'}: missing arrays {missing}")
        bank = FilterBank.from_arrays(data, source=str(root / "persistence.npz"))
        n = len(data["point_ids"])
        desc = _load_descriptors(root, meta)
        for name, a in [("xyz", data["xyz"]), ("q25", data["q25"]), ("q75", data["q75"]),
                        ("votes", data["votes"]), ("descriptors.npy", desc)]:
            if a is not None and len(a) != n:
                raise MapError(f"{root}: {name} has {len(a)} rows, point_ids has {n}")
        if len(bank) != n:
            raise MapError(f"{root}: filter bank has {len(bank)} filters, point_ids has {n}")
        rec = pycolmap.Reconstruction()
        rec.read(root / "sparse")
        sim3 = Sim3.from_json(meta["sim3"]) if meta.get("sim3") else None
        archive = PointArchive.load(root / ARCHIVE_FILE) if (root / ARCHIVE_FILE).exists() else None
        pmap = cls(
            root=root,
            reconstruction=rec,
            point_ids=data["point_ids"].astype(np.int64),
            xyz=data["xyz"].astype(np.float64),
            q25=data["q25"].astype(np.float64),
            q75=data["q75"].astype(np.float64),
            k=bank.k,
            lam=bank.lam,
            t0=bank.t0,
            votes=data["votes"].astype(np.int32),
            bank=bank,
            descriptors=desc,
            sim3=sim3,
            meta=meta,
            archive=archive,
            load_s=time.perf_counter() - t_load,
        )
        object.__setattr__(pmap, "_on_disk", root)
        return pmap


def as_map(pmap: PersistentMap | str | os.PathLike) -> PersistentMap:
    """A loaded map as it is, a MAPDIR path loaded."""
    return PersistentMap.load(Path(pmap)) if isinstance(pmap, (str, os.PathLike)) else pmap


def _load_descriptors(root: Path, meta: dict[str, Any]) -> np.ndarray | None:
    """descriptors.npy, or None for a map that says it has none (``presist attach`` without descriptors)."""
    p = root / "descriptors.npy"
    if p.exists():
        return np.load(p, allow_pickle=False)
    if (meta.get("descriptors") or {}).get("kind") == "none":
        return None
    raise MapError(f"{root}: missing descriptors.npy (incomplete map; rebuild with `presist map`)")


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serializable")
