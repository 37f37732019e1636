"""``presist localize MAPDIR DATASET --out results.jsonl --ray ADDRESS``: queries sharded over Ray actors.

The map goes once into the object store (MAPDIR's files as one tar, ``mapping.ray_cluster.pack_dir``;
the driver first opens or builds its saved search graph, so no worker rebuilds it). Each actor
unpacks it once, loads it (``PersistentMap.load``), prepares a :class:`~reloc.localize.Localizer`
and localizes the shards of queries it is given; the driver writes their lines with the serial
run's writer (``reloc.results.ResultsWriter``: the same ``config_id``, the same resume). Every query
is independent when the map does not change (RANSAC is seeded per image name), so the file holds
the serial run's lines, timings aside (the same rows after sorting by image).

Faults: an actor that dies is restarted and its shard rerun (``ray_cluster.RETRIES`` times); a line
is keyed by image and the first one of an image is kept, so a rerun shard writes nothing twice.
The dataset folder (and ``--feature-cache``) must be readable from every worker: on one machine it
is; on a cluster, a shared file system. With ``--update`` the map changes after every query:
``reloc.ray_update`` runs those.
"""
from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .localize import LocalizeConfig, LocalizeError, Localizer, require_queries, select_queries
from .results import ResultRows, ResultsWriter, config_id, map_fields

if TYPE_CHECKING:
    from presist.mapping.dataset import Dataset
    from presist.mapping.persistent_map import PersistentMap

__all__ = ["LocalizeActor", "localize_to_file_ray", "map_blob", "start_actors"]


class LocalizeActor:
    """One worker: the map unpacked and loaded once, then shards of ``(run index, image name)``."""

    def __init__(self, blob: bytes, dataset: str, conf: dict[str, Any], feature_cache: str | None, threads: int):
        from threadpoolctl import threadpool_limits

        from presist.mapping.dataset import load
        from presist.mapping.persistent_map import PersistentMap
        from presist.mapping.ray_cluster import unpack_dir

        threadpool_limits(max(1, threads))
        t0 = time.perf_counter()
        root = self.unpacked_to = unpack_dir(blob, prefix="presist-map-")
        try:
            self.pmap = PersistentMap.load(root)
            self.ds = load(dataset)
            self.conf = LocalizeConfig.from_dict(conf)
            self.loc = Localizer(self.pmap, self.conf, feature_cache)
            self.loc.require_descriptors()
            self.load_info = {**self.loc.prepare(), "unpack_load_s": time.perf_counter() - t0}
        finally:
            # Ray ends an actor by killing its process, so unpack_dir's atexit never runs and every
            # actor would leave a copy of the map in the node's temp folder. Once loaded and prepared
            # nothing is read from the folder again (the search graph is memory-mapped, and a
            # mapping outlives its file's unlink), so it goes now.
            shutil.rmtree(root, ignore_errors=True)
        self.rows = ResultRows(self.pmap, self.ds, self.conf, with_map=False)
        self.by_name = {im.name: im for im in self.ds.images}

    def info(self) -> dict[str, Any]:
        return {"pid": os.getpid(), "unpacked_to": self.unpacked_to, **self.load_info}

    def localize(self, shard: list[tuple[int, str]]) -> list[dict[str, Any]]:
        from presist.mapping.sfm import quiet_colmap

        quiet_colmap(False)
        out = []
        for i, name in shard:
            res = self.loc.localize_one(self.ds, self.by_name[name])
            res.run_index = i
            if i == 0:
                res.map_load = self.load_info
            out.append(self.rows(res))
        return out


def map_blob(pmap: PersistentMap, conf: LocalizeConfig) -> bytes:
    """MAPDIR as the bytes that go into the object store, its search graph current first."""
    from presist.mapping.ray_cluster import pack_dir

    root = getattr(pmap, "root", None)
    if root is None or not (Path(root) / "map.json").is_file():
        raise LocalizeError("--ray ships the map from its folder: save it first (PersistentMap.save / presist map)")
    loc = Localizer(pmap, conf)
    loc.require_descriptors()
    loc.prepare()  # opens the saved graph, or builds it once and saves it into MAPDIR
    return pack_dir(root)


def start_actors(blob_ref: Any, dataset: Dataset, conf: LocalizeConfig, n: int, threads: int,
                 feature_cache: str | os.PathLike[str] | None) -> list[Any]:
    import ray

    from presist.mapping.ray_cluster import RETRIES

    Actor = ray.remote(max_restarts=RETRIES, max_task_retries=RETRIES)(LocalizeActor)
    return [Actor.options(num_cpus=threads).remote(blob_ref, str(Path(dataset.root).resolve()), conf.to_dict(),
                                                   None if feature_cache is None else str(feature_cache), threads)
            for _ in range(n)]


def run_shards(actors: list[Any], shards: list[list[tuple[int, str]]],
               on_rows: Callable[[list[dict[str, Any]]], None]) -> None:
    """Each shard to the least busy actor (two in flight per actor); ``on_rows`` as each comes back."""
    from presist.mapping.ray_cluster import run_on_actors

    run_on_actors(actors, shards, "localize", on_rows)


def localize_to_file_ray(
    map_dir: str | os.PathLike[str] | PersistentMap,
    dataset: str | os.PathLike[str] | Dataset,
    out: str | os.PathLike[str],
    address: str,
    conf: LocalizeConfig | dict[str, Any] | None = None,
    images: Iterable[str] | None = None,
    workers: int | None = None,
    shard_size: int | None = None,
    threads: int = 1,
    feature_cache: str | os.PathLike[str] | None = None,
    log: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """:func:`reloc.results.localize_to_file` on a Ray cluster: the same file, resumed the same way;
    returns the lines of this configuration, in query order."""
    import ray

    from presist.mapping.dataset import as_dataset
    from presist.mapping.persistent_map import as_map
    from presist.mapping.ray_cluster import connect

    conf = LocalizeConfig.from_dict(conf)
    pmap = as_map(map_dir)
    ds = as_dataset(dataset)
    require_queries(ds, images)
    cid = config_id(pmap, ds, conf)
    writer = ResultsWriter(Path(out), cid, conf.method)
    todo = [im.name for im in select_queries(ds, images) if im.name not in writer.done]
    if todo:
        info = connect(address, log=log)
        blob = map_blob(pmap, conf)
        ref = ray.put(blob)  # once: every actor reads this one copy
        n = max(1, min(workers or max(1, int(info.cpus) // max(threads, 1)), len(todo)))
        size = shard_size or max(1, min(16, math.ceil(len(todo) / (4 * n))))
        shards = [[(i, todo[i]) for i in range(j, min(j + size, len(todo)))] for j in range(0, len(todo), size)]
        fields = map_fields(pmap)
        actors = start_actors(ref, ds, conf, n, threads, feature_cache)

        def add(rows: list[dict[str, Any]]) -> None:
            for row in rows:
                if row["image"] not in writer.done:  # a rerun shard's copy: the first one stays
                    writer.add({**row, **fields})

        try:
            run_shards(actors, shards, add)
        finally:
            writer.flush()
            for a in actors:
                ray.kill(a)
            del ref
    writer.flush()
    wanted = [im.name for im in select_queries(ds, images)]
    by_name = {r["image"]: r for r in writer.mine}
    return [by_name[n] for n in wanted if n in by_name]
