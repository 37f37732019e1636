"""Named points where a test makes the running process kill itself (SIGKILL) or wait.

Resume tests need a kill at an exact place, in a real process, every time. With the environment
variable ``PRESIST_KILL_AT=NAME[:N]`` the process sends itself SIGKILL the N-th time (default 1)
it reaches the point ``NAME``: a real kill (no cleanup, no flush, no ``finally``), and a
deterministic one. ``PRESIST_PAUSE_AT=NAME`` with ``PRESIST_PAUSE_FILE=PATH`` makes it create
``PATH.reached`` there and wait (up to 120 s) until ``PATH`` exists: a process that holds its locks
while another one is tried. Without the variables a point costs one dictionary lookup.

Points: ``evidence:locked`` (the log's lock taken), ``evidence:before_record`` (the query's
evidence is in the filters, its record not yet written), ``evidence:mid_record`` (half the record
line written and fsynced: a torn record), ``evidence:after_record`` (the record is on disk, its
results row not yet in results.jsonl), ``results:after_flush`` (results.jsonl rewritten).
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

KILL_ENV, PAUSE_ENV, PAUSE_FILE_ENV = "PRESIST_KILL_AT", "PRESIST_PAUSE_AT", "PRESIST_PAUSE_FILE"
_seen: dict[str, int] = {}


def _kill_spec() -> tuple[str, int] | None:
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return None
    name, _, n = spec.rpartition(":") if spec.rsplit(":", 1)[-1].isdigit() else (spec, "", "1")
    return name, int(n or 1)


def should_kill(name: str) -> bool:
    """True when this is the N-th time at ``name`` and PRESIST_KILL_AT asks for a kill here."""
    spec = _kill_spec()
    if spec is None or spec[0] != name:
        return False
    _seen[name] = _seen.get(name, 0) + 1
    return _seen[name] == spec[1]


def kill() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def point(name: str) -> None:
    """Kill or pause here if the environment asks for it (see the module doc)."""
    if should_kill(name):
        kill()
    if os.environ.get(PAUSE_ENV) == name and os.environ.get(PAUSE_FILE_ENV):
        go = Path(os.environ[PAUSE_FILE_ENV])
        Path(str(go) + ".reached").write_text(str(os.getpid()))
        deadline = time.monotonic() + 120.0
        while not go.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
