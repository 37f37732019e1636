"""The map's descriptor search index: a faiss HNSW graph over the map's unit-L2 descriptors (on a
compacted map, the map's rows and then its archive's: the rows the whole-map ratio test searches,
``PersistentMap.search_rows``).

Built once, when a map is written (``PersistentMap.save``: ``presist map``, ``attach``, and every
stage that writes a map through it), saved beside the descriptors, and opened with the map, so
that no query pays for a build (a lazily built graph cost the first query of a run 3.6-5 s on the
demo map, 2 cores)::

    MAPDIR/descriptor_index.faiss   faiss.write_index of an IndexHNSWSQ (fp16 vectors; or an
                                    IndexHNSWFlat, float32), L2, faiss's own format
    MAPDIR/descriptor_index.json    {format, version, fingerprint, points, dim, m, ef_construction,
                                     storage, faiss, build_s}

Staleness: ``fingerprint`` is a SHA-1 of the point ids and the stored (uint8) descriptors, rows in
map order (then the archive's; a map without an archive: its own rows only). A map whose index file is missing, unreadable, stale (the point set or a descriptor
changed) or built with other graph settings is rebuilt once, with a message, and written back into
MAPDIR (atomically; a read-only MAPDIR keeps the rebuilt graph in memory and says so).

Opening: ``faiss.read_index(path, faiss.IO_FLAG_MMAP_IFC)``. faiss 1.16 maps the vector storage
of an ``IndexFlatCodes`` (the HNSW graph's ``storage``: 2 x 128 bytes per point in fp16, most of the
file) in place from the file, zero-copy, and reads the graph's links into memory (``IO_FLAG_MMAP``
maps the file too but copies every array out of the mapping, so it saves nothing). The mapped
pages are shared by every process that opens the same file (``--workers`` forks, several
localizers on one machine) and are read from disk only when a search touches them. The file is
never written in place (a save writes a new directory and renames it), so a mapping stays valid
even after a later save replaced the map.

The graph is built on one thread: faiss inserts in parallel with per-node locks, which makes the
graph depend on thread timing; one thread gives the same graph every build, so a saved graph, a
rebuilt one and one built in memory by ``reloc.matching.HnswIndex`` are the same graph and give
the same matches (tests check both).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from presist.persistence.config import DictConfig

INDEX_FILE = "descriptor_index.faiss"
META_FILE = "descriptor_index.json"
FORMAT = "presist-descriptor-index"
VERSION = 1
STORAGES = ("fp16", "flat")


class DescriptorIndexError(ValueError):
    pass


@dataclass
class IndexConfig(DictConfig):
    """HNSW graph settings (``reloc.matching.MatchConfig.hnsw_m`` / ``hnsw_ef_construction``)."""

    _error = DescriptorIndexError
    _what = "descriptor index option"

    m: int = 16  # graph degree (faiss M): more -> better recall, slower build and search
    ef_construction: int = 80  # candidates kept while inserting a point (build quality)
    # How the graph stores the vectors it compares: fp16 (IndexHNSWSQ, QT_fp16: half the bytes of
    # float32, so half the memory traffic of a walk, which is what a search costs; unit SIFT rows
    # lose nothing a ratio test sees, see docs/speed.md) | flat (IndexHNSWFlat, float32)
    storage: str = "fp16"

    def __post_init__(self) -> None:
        for name in ("m", "ef_construction"):
            if int(getattr(self, name)) < 2:
                raise DescriptorIndexError(f"{name}: must be >= 2, got {getattr(self, name)}")
        if self.storage not in STORAGES:
            raise DescriptorIndexError(f"storage: expected one of {STORAGES}, got {self.storage!r}")


def faiss_module() -> Any:
    try:
        import faiss
    except ImportError as e:  # pragma: no cover - faiss-cpu is a dependency
        raise DescriptorIndexError(
            "the HNSW descriptor index needs faiss (pip install faiss-cpu, a dependency of presist); "
            "or match with method 'brute' (exact, --matcher brute)") from e
    return faiss


def build_hnsw(unit: np.ndarray, conf: IndexConfig | dict[str, Any] | None = None) -> Any:
    """A faiss HNSW graph (L2; ``IndexHNSWSQ`` fp16 or ``IndexHNSWFlat``, ``conf.storage``) over the
    rows of ``unit`` (float32), inserted on one thread (the same graph every build)."""
    faiss = faiss_module()
    conf = IndexConfig.from_dict(conf)
    x = np.ascontiguousarray(unit, dtype=np.float32)
    if x.ndim != 2:
        raise DescriptorIndexError(f"descriptors: expected a 2-D (N, D) array, got shape {x.shape}")
    d = int(x.shape[1])
    if conf.storage == "flat":
        index = faiss.IndexHNSWFlat(d, int(conf.m))
    else:
        index = faiss.IndexHNSWSQ(d, faiss.ScalarQuantizer.QT_fp16, int(conf.m))
    index.hnsw.efConstruction = int(conf.ef_construction)
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        if len(x):
            index.train(x)  # fp16 learns nothing from the data (a fixed conversion); flat: no-op
            index.add(x)
    finally:
        faiss.omp_set_num_threads(threads)
    return index


def fingerprint(point_ids: np.ndarray, descriptors: np.ndarray) -> str:
    """SHA-1 of the point ids and the stored descriptors (rows in map order, shapes and dtypes in)."""
    ids = np.ascontiguousarray(point_ids, dtype=np.int64)
    desc = np.ascontiguousarray(descriptors)
    h = hashlib.sha1()
    h.update(f"{ids.shape}|{desc.shape}|{desc.dtype.str}|".encode())
    h.update(memoryview(ids).cast("B"))
    h.update(memoryview(desc).cast("B"))
    return h.hexdigest()


@dataclass
class DescriptorIndex:
    """An opened (or built) graph and where it came from."""

    index: Any  # faiss.IndexHNSWFlat over the map's unit descriptors, rows = map rows
    conf: IndexConfig
    fingerprint: str
    source: str  # "file": read from MAPDIR | "built": built in memory | "rebuilt": file missing/stale, rebuilt
    time_s: float  # opening (fingerprint + read) or building (+ writing back)
    build_s: float | None = None  # the build's own time (when it was built: here, or when the map was saved)
    mmap: bool = False  # vector storage memory-mapped from the file
    note: str | None = None  # why it was rebuilt / not written back

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def info(self) -> dict[str, Any]:
        """What a results line / map.json says about it (no arrays)."""
        return {"source": self.source, "time_s": self.time_s, "build_s": self.build_s, "mmap": self.mmap,
                "points": len(self), "m": self.conf.m, "ef_construction": self.conf.ef_construction,
                "storage": self.conf.storage, "note": self.note}


def _meta(idx: DescriptorIndex) -> dict[str, Any]:
    faiss = faiss_module()
    return {"format": FORMAT, "version": VERSION, "fingerprint": idx.fingerprint, "points": len(idx),
            "dim": int(idx.index.d), "m": idx.conf.m, "ef_construction": idx.conf.ef_construction,
            "storage": idx.conf.storage, "faiss": getattr(faiss, "__version__", None), "build_s": idx.build_s}


def write(root: str | os.PathLike, idx: DescriptorIndex) -> None:
    """Write the graph and its sidecar into ``root`` atomically (the graph first, then the sidecar that
    vouches for it: a reader that reads the sidecar first never pairs it with an older graph)."""
    faiss = faiss_module()
    from presist.persistence.atomic import atomic_write_text

    root = Path(root)
    fd, tmp = tempfile.mkstemp(dir=root, prefix=f".{INDEX_FILE}.", suffix=".tmp")
    os.close(fd)
    try:
        faiss.write_index(idx.index, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, root / INDEX_FILE)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    atomic_write_text(root / META_FILE, json.dumps(_meta(idx), indent=2) + "\n")


def read(root: str | os.PathLike, fp: str, conf: IndexConfig, dim: int, n: int,
         mmap: bool = True) -> tuple[DescriptorIndex | None, str]:
    """(the saved graph, "") when MAPDIR holds one for this fingerprint and these settings, else
    (None, why not)."""
    faiss = faiss_module()
    root = Path(root)
    t0 = time.perf_counter()
    mp, ip = root / META_FILE, root / INDEX_FILE
    if not mp.is_file() or not ip.is_file():
        return None, f"no {INDEX_FILE} in the map"
    try:
        meta = json.loads(mp.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return None, f"{META_FILE} unreadable ({e})"
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") != VERSION:
        return None, f"{META_FILE} is not a version-{VERSION} {FORMAT} file"
    if meta.get("fingerprint") != fp:
        return None, "stale (the map's points or descriptors changed since it was built)"
    saved = (meta.get("m"), meta.get("ef_construction"), meta.get("storage", "flat"))
    if saved != (conf.m, conf.ef_construction, conf.storage):
        return None, (f"built with m={saved[0]}, ef_construction={saved[1]}, storage={saved[2]}; "
                      f"m={conf.m}, ef_construction={conf.ef_construction}, storage={conf.storage} asked for")
    try:
        index = faiss.read_index(str(ip), faiss.IO_FLAG_MMAP_IFC if mmap else 0)
    except RuntimeError as e:  # faiss raises RuntimeError on a truncated / foreign file
        return None, f"{INDEX_FILE} unreadable ({str(e).splitlines()[0][:200]})"
    if int(index.ntotal) != n or int(index.d) != dim or not hasattr(index, "hnsw"):
        return None, f"{INDEX_FILE} holds {index.ntotal} x {index.d}, the map {n} x {dim}"
    return DescriptorIndex(index, conf, fp, "file", time.perf_counter() - t0, meta.get("build_s"), mmap), ""


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def open_index(
    root: str | os.PathLike | None,
    point_ids: np.ndarray,
    descriptors: np.ndarray,
    unit: np.ndarray | Callable[[], np.ndarray],
    conf: IndexConfig | dict[str, Any] | None = None,
    write_back: bool = True,
    log: Callable[[str], None] | None = _stderr,
    fp: str | None = None,
) -> DescriptorIndex:
    """The map's graph: read from ``root`` when it holds a current one, else built (and, when
    ``root`` is a map folder and ``write_back``, saved there, with a message through ``log``).

    ``unit``: the unit float32 rows the graph indexes (or a function returning them: they are only
    needed to build)."""
    conf = IndexConfig.from_dict(conf)
    t0 = time.perf_counter()
    fp = fp or fingerprint(point_ids, descriptors)
    n, dim = int(np.shape(descriptors)[0]), int(np.shape(descriptors)[1])
    why = "the map is not on disk"
    if root is not None:
        got, why = read(root, fp, conf, dim, n)
        if got is not None:
            got.time_s = time.perf_counter() - t0
            return got
    rows = unit() if callable(unit) else unit
    tb = time.perf_counter()
    index = build_hnsw(rows, conf)
    build_s = time.perf_counter() - tb
    idx = DescriptorIndex(index, conf, fp, "built" if root is None else "rebuilt", 0.0, build_s)
    if root is not None:
        idx.note = why
        # A graph with other settings than the saved one is this run's own and the map's stays, unless
        # it is the default one (what a save writes now), which replaces a graph of other settings.
        own = why.startswith("built with") and conf != IndexConfig()
        saved = " (kept in memory; the map's own graph is left as it is)" if own else ""
        if write_back and not own:
            try:
                write(root, idx)
                saved = f", saved to {Path(root) / INDEX_FILE}"
            except OSError as e:
                idx.note = f"{why}; not saved ({e.strerror or e})"
                saved = f" (not saved: {e.strerror or e}; kept in memory)"
        if log is not None:
            log(f"{root}: descriptor index {why}: rebuilt it ({n} points, m={conf.m}, "
                f"{build_s:.1f} s){saved}")
    idx.time_s = time.perf_counter() - t0
    return idx
