"""One writer at a time: an OS file lock (``fcntl.flock``) beside the file it guards.

``hold_lock(path, what)`` takes an exclusive, non-blocking lock on ``path + ".lock"`` and writes
who holds it there (pid, host, start time, command). A second process asking for the same lock
gets a :class:`LockHeld` error that names the holder and the fix. The lock belongs to the open file
description, so it goes away with its process however that ends (a SIGKILL included): a
``.lock`` file left on disk holds nothing, and there is no stale lock to clean up. ``flock`` is
advisory and local: processes on other hosts sharing the file over NFS are not excluded by it.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["FileLock", "LockHeld", "hold_lock", "lock_path"]


class LockHeld(RuntimeError):
    """Another process holds the lock (its holder is in the message)."""


def lock_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".lock")


@dataclass
class FileLock:
    """An acquired lock; :meth:`release` (or the process ending) frees it."""

    path: Path
    fd: int | None

    def release(self) -> None:
        if self.fd is not None:
            import fcntl

            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None

    def __enter__(self) -> FileLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a lock dropped without release() is freed with its object
        try:
            self.release()
        except Exception:
            pass


def _holder_text(p: Path) -> str:
    try:
        doc = json.loads(p.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        doc = {}
    if not doc:
        return "another process (it has not written its name yet)"
    started = doc.get("started")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
    return f"pid {doc.get('pid')} on host {doc.get('host')} since {when} (command: {doc.get('command')})"


def hold_lock(path: str | os.PathLike, what: str = "this file") -> FileLock:
    """Lock ``path`` for this process (exclusive, not waiting); raises :class:`LockHeld` naming the holder."""
    import fcntl

    p = lock_path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise LockHeld(
            f"{path}: {what} is being written by {_holder_text(p)}. Two writers would interleave it; wait for "
            f"that run to finish (or stop it), then rerun this command, which resumes; or write to another file. "
            f"The lock is an OS lock on {p} held by the running process, so it is freed when that process ends "
            "(deleting the .lock file does not free it)") from None
    doc = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time(),
           "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else ""}
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(doc) + "\n").encode(), 0)
    return FileLock(p, fd)
