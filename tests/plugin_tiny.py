"""The tiny synthetic store with oracle priors and its `presist map` map, built once per test
process and shared by the attach / correspondences / hloc tests (read-only for them)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

_CACHE: dict[str, Any] = {}


def tiny_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(dataset dir, priors.jsonl, MAPDIR); MAPDIR.work holds the COLMAP database."""
    if "tiny" not in _CACHE:
        pytest.importorskip("mapping.synth", reason="mapping/synth/ (synthetic store) not available")
        from mapping.build import build_map
        from mapping.synth import generate
        from reloc import cli

        root = tmp_path_factory.mktemp("plugin_tiny")
        ds, priors, mapdir = root / "dataset", root / "priors.jsonl", root / "map"
        generate(ds, preset="tiny", seed=0)
        assert cli.main(["priors", "oracle", str(ds), "--out", str(priors)]) == 0
        build_map(ds, mapdir, priors, log=lambda s: None)
        _CACHE["tiny"] = (ds, priors, mapdir)
    return _CACHE["tiny"]
