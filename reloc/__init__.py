"""Query → pruned pose, evaluation, reports, and the presist CLI."""
from __future__ import annotations

from typing import Any


def __getattr__(name: str) -> Any:
    # reloc.filter_correspondences without importing the localizer (and pycolmap) on `import reloc`,
    # so `presist --help` stays fast.
    if name == "filter_correspondences":
        from .correspondences import filter_correspondences

        return filter_correspondences
    raise AttributeError(f"module 'reloc' has no attribute {name!r}")
