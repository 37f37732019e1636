"""The one home of the Ray cluster connection: ``--ray ADDRESS`` on presist's batch stages.

``presist priors vis|lang``, ``presist localize`` and ``presist map`` (its feature extraction) take
``--ray ADDRESS``: ``local`` starts an in-process cluster sized to this machine, ``auto`` joins the
cluster whose address is in ``$RAY_ADDRESS``, anything else is a cluster address
(``ray://host:10001`` or ``host:6379``). Ray is an optional extra (``pip install presist[ray]``):
this module imports it only inside :func:`connect`, and nothing imports this module without
``--ray``. It lives in ``mapping`` (the lowest layer with a batch stage: the feature extraction and
the priors CLIs); ``reloc``'s runners use it too.

A cluster already joined in this process (a test session's shared ``ray.init(num_cpus=2)``, or a
caller's own ``ray.init``) is reused as it is, whatever the address says.
"""
from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

__all__ = ["ClusterInfo", "RayUnavailableError", "add_ray_argument", "connect", "pack_dir", "unpack_dir",
           "RETRIES"]

RAY_HELP = ("run this stage's batch work on a Ray cluster: 'local' (an in-process cluster sized to this machine), "
            "'auto' (join the cluster in $RAY_ADDRESS) or a cluster address (ray://HOST:10001, HOST:6379); "
            "needs the ray extra (pip install 'presist[ray]')")
# A worker process that dies (killed, out of memory, node lost) is restarted and its task rerun
# this many times before the stage fails; every stage's output is keyed by image, so a rerun task's
# result replaces, never duplicates, the lost one.
RETRIES = 3


class RayUnavailableError(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached."""


@dataclass(frozen=True)
class ClusterInfo:
    address: str  # what was asked: local / auto / the address
    cpus: float
    gpus: float
    nodes: int
    started: bool  # this call started (or joined) it; False: one was already joined in this process

    def describe(self) -> str:
        return (f"Ray cluster ({self.address}{'' if self.started else ', already joined'}): {self.nodes} node(s), "
                f"{self.cpus:g} CPUs, {self.gpus:g} GPUs")


def add_ray_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup, what: str = "") -> None:
    parser.add_argument("--ray", metavar="ADDRESS", default=None,
                        help=RAY_HELP + (f"; {what}" if what else ""))


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - the extra is installed by `make test`
        raise RayUnavailableError(f"--ray needs Ray, which is not installed ({e}); install the extra: "
                                  "pip install 'presist[ray]'") from None
    return ray


def connect(address: str, log: Callable[[str], None] | None = None) -> ClusterInfo:
    """Join (or start) the cluster named by ``address``; returns its size."""
    ray = _import_ray()
    if not address:
        raise RayUnavailableError("--ray: give an address: local, auto or HOST:PORT")
    started = False
    if not ray.is_initialized():
        started = True
        # Workers run with this process's interpreter and environment on a local cluster; on a real
        # cluster presist (with the same version) must be installed on every node.
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                              "logging_level": "WARNING", "configure_logging": True}
        try:
            if address == "local":
                ray.init(num_cpus=os.cpu_count() or 1, **kw)
            elif address == "auto":
                if not os.environ.get("RAY_ADDRESS"):
                    raise RayUnavailableError("--ray auto joins the cluster in $RAY_ADDRESS, which is not set; "
                                              "give the address (--ray HOST:6379) or --ray local")
                ray.init(address="auto", **{k: v for k, v in kw.items() if k != "include_dashboard"})
            else:
                ray.init(address=address, **{k: v for k, v in kw.items() if k != "include_dashboard"})
        except RayUnavailableError:
            raise
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise RayUnavailableError(f"--ray {address}: cannot join the cluster: {e}") from None
    res = ray.cluster_resources()
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    info = ClusterInfo(address, float(res.get("CPU", 0.0)), float(res.get("GPU", 0.0)), nodes, started)
    if log is not None:
        log(info.describe())
    return info


# ----------------------------------------------------------------------------- shipping folders


def pack_dir(root: str | os.PathLike[str]) -> bytes:
    """A folder's files as one uncompressed tar (what goes into the object store once)."""
    import io
    import tarfile
    from pathlib import Path

    root = Path(root)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                tar.add(p, arcname=str(p.relative_to(root)), recursive=False)
    return buf.getvalue()


def unpack_dir(blob: bytes, prefix: str = "presist-") -> str:
    """:func:`pack_dir`'s bytes into a fresh temporary folder, removed when the process exits
    normally (atexit); a process that is killed (a Ray actor) must remove it itself."""
    import atexit
    import io
    import shutil
    import tarfile
    import tempfile

    out = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, out, True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
        tar.extractall(out, filter="data")
    return out


def run_on_actors(actors: list[Any], items: Iterable[Any], method: str, on_result: Callable[[Any], None],
                  per_actor: int = 2) -> None:
    """``actor.<method>.remote(item)`` for each item, on the least busy actor (at most ``per_actor``
    in flight each, so a slow actor is not handed a long queue); ``on_result`` with each result as
    it comes back (completion order). Returns when every item is done."""
    ray = _import_ray()
    busy: dict[Any, int] = {}  # object ref -> actor index
    load = [0] * len(actors)
    it = iter(items)
    while True:
        while len(busy) < per_actor * len(actors):
            item = next(it, None)
            if item is None:
                break
            a = min(range(len(actors)), key=lambda k: load[k])
            busy[getattr(actors[a], method).remote(item)] = a
            load[a] += 1
        if not busy:
            return
        ready, _ = ray.wait(list(busy), num_returns=1)
        for ref in ready:
            load[busy.pop(ref)] -= 1
            on_result(ray.get(ref))
