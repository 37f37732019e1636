"""One real local Ray cluster per test session (``ray.init(num_cpus=2)`` takes seconds), shared by
every Ray test module; presist's ``--ray`` runs join it (``mapping.ray_cluster.connect`` reuses a
cluster already joined in the process)."""
from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest


def ray_cluster() -> Any:
    try:
        import ray
    except ImportError:  # pragma: no cover - `make test` installs the ray extra
        pytest.skip("ray is not installed (pip install 'presist[ray]'; make test installs it)")
    for attempt in range(2):
        if ray.is_initialized():
            break
        try:
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
        except Exception:  # "node timed out during startup" on a machine busy with other jobs: once more
            ray.shutdown()
            if attempt:
                raise
    return ray


def worker_pids(title: str) -> list[int]:
    """Ray worker processes whose title (``ray::ClassName...``) contains ``title``."""
    import psutil

    out = []
    for p in psutil.process_iter(["pid", "cmdline"]):
        cmd = " ".join(p.info.get("cmdline") or [])
        if cmd.startswith("ray::") and title in cmd:
            out.append(p.info["pid"])
    return out


class Killer(threading.Thread):
    """Kills (SIGKILL) one Ray worker whose title holds ``title`` once ``ready()`` is true: a real
    worker death mid-job, which Ray must retry. ``killed`` holds the pid; ``when`` what ready saw."""

    def __init__(self, title: str, ready: Callable[[], Any], timeout_s: float = 300.0):
        super().__init__(daemon=True)
        self.title, self.ready, self.timeout_s = title, ready, timeout_s
        self.killed: int | None = None
        self.when: Any = None
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set() and time.monotonic() - t0 < self.timeout_s:
            try:
                seen = self.ready()
            except Exception:  # a file being replaced: look again
                seen = None
            if seen:
                pids = worker_pids(self.title)
                if pids:
                    os.kill(pids[0], signal.SIGKILL)
                    self.killed, self.when = pids[0], seen
                    return
            time.sleep(0.02)
