"""``presist priors vis|lang ... --ray ADDRESS``: what the Ray runs of the priors sources share (their
options, the priors file kept per image); the runners are ``priors_vis.vis_priors_ray`` and
``priors_lang.lang_priors_ray``. Nothing here imports ray.

* **vis**: a Ray Data pipeline over the images still to do, ``map_batches`` with one actor per
  model (the checkpoint loads once per actor; ``num_gpus=1`` per actor when the cluster has GPUs and
  no ``--device cpu``). Each image is one forward pass with the serial run's numerics (the same
  per-image inference, the same torch thread count: ``--threads``, default 1 per actor), so on CPU
  the file is bit-identical to ``presist priors vis --threads N``'s.
* **lang**: one actor per (VLM server, slot): ``--endpoint URL1,URL2,...`` names several servers;
  each server gets ``--ray-actors-per-server`` actors (default 1) that share its ``--concurrency``
  (requests in flight per server, as in the serial run). Batches of images go to the least busy
  actor. Each actor runs the serial pipeline (``persistence.lang.pipeline.predict``: the same answer
  cache, retries and repair turns), so a cached answer is never asked again, whichever node asks.

Both write the same priors file as the serial run, rewritten atomically as batches come back, so a
rerun after a kill redoes only the images missing from it. A worker that dies is restarted and its
batch rerun (``ray_cluster.RETRIES`` times); results are keyed by image and the first one of an
image wins, so a rerun batch never writes a line twice.

The dataset folder (and the lang cache folder) must be readable from every worker: on one machine it
is; on a cluster, a shared file system.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from presist.persistence.priors_file import PriorRecord, write_priors

__all__ = ["Collector", "add_ray_arguments"]

FLUSH_EVERY_S = 10.0


def add_ray_arguments(parser: argparse.ArgumentParser, source: str) -> None:
    from presist.mapping.ray_cluster import add_ray_argument

    g = parser.add_argument_group("Ray (batch work on a cluster)")
    add_ray_argument(g, "the same priors file as without it")
    if source == "vis":
        g.add_argument("--ray-workers", type=int, metavar="N",
                       help="model actors (default: one per GPU when the cluster has GPUs, else CPUs / --threads)")
        g.add_argument("--ray-batch", type=int, default=4, metavar="N", help="images per batch (default 4)")
    else:
        g.add_argument("--ray-actors-per-server", type=int, default=1, metavar="N",
                       help="actors per server in --endpoint (they share its --concurrency; default 1)")
        g.add_argument("--ray-batch", type=int, default=4, metavar="N", help="images per batch (default 4)")


class Collector:
    """Records per image (the first result of an image wins), flushed atomically to ``out``."""

    def __init__(self, out: Path, records: list[PriorRecord], order: dict[tuple[str, int], int],
                 flush_every_s: float):
        self.out, self.order, self.flush_every_s = out, order, flush_every_s
        self.by_image: dict[str, list[PriorRecord]] = {}
        for r in records:
            self.by_image.setdefault(r.image, []).append(r)
        self.last = time.perf_counter()
        self.duplicates = 0

    def add(self, image: str, recs: list[PriorRecord]) -> None:
        if image in self.by_image:
            self.duplicates += 1  # a rerun batch's copy: the first one stays
            return
        self.by_image[image] = recs
        if time.perf_counter() - self.last >= self.flush_every_s:
            self.flush()

    def records(self) -> list[PriorRecord]:
        recs = [r for rs in self.by_image.values() for r in rs]
        recs.sort(key=lambda r: self.order.get(r.key, len(self.order)))
        return recs

    def flush(self) -> None:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        write_priors(self.out, self.records())
        self.last = time.perf_counter()
