"""PreSIST-Vis checkpoints: ``torch.save`` of state dicts + config + target stats + versions.

Read back with ``torch.load(weights_only=True)`` (no pickled code runs). With a pretrained
backbone the frozen backbone weights are not stored (they come from the same weights file);
with a random-init backbone everything is stored, so the file alone rebuilds the model.
"""
from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from presist.persistence.atomic import atomic_write_bytes
from presist.persistence.vis.model import TargetStats, VisConfig, VisError, VisModel

__all__ = ["FORMAT", "VERSION", "file_sha1", "load_checkpoint", "load_model", "save_checkpoint", "versions"]

FORMAT = "presist-vis"
VERSION = 1


def versions() -> dict[str, str]:
    import timm

    # str(): torch.__version__ is a TorchVersion, which weights_only loading refuses.
    return {"torch": str(torch.__version__), "timm": str(timm.__version__), "format": f"{FORMAT}/{VERSION}"}


def file_sha1(path: str | os.PathLike[str]) -> str:
    """SHA-1 of a file (hex), read in chunks: a backbone weights file is ~1 GB."""
    import hashlib

    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def model_state(model: VisModel) -> dict[str, torch.Tensor]:
    """The state dict without the frozen pretrained backbone weights."""
    skip = model.backbone_param_names()
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items() if k not in skip}


def save_checkpoint(path: str | os.PathLike[str], model: VisModel, stats: TargetStats, **extra: Any) -> None:
    """Write atomically: a crash leaves the previous checkpoint, never half a file."""
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.cfg.to_dict(),
        "target_stats": stats.to_dict(),
        "model": model_state(model),
        "versions": versions(),
    }
    doc.update(extra)
    buf = io.BytesIO()
    torch.save(doc, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint dict; a missing, truncated or foreign file is a VisError saying which."""
    path = Path(path)
    if not path.is_file():
        raise VisError(f"checkpoint {path} not found (train one with `presist vis train DATASET --priors P --out {path}`)")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "Weights only load failed" in first:
            raise VisError(
                f"checkpoint {path} holds Python objects besides tensors and plain data, so it was not written "
                "by `presist vis train` and is not loaded (no pickled code runs); pass a PreSIST-Vis checkpoint"
            ) from None
        raise VisError(
            f"checkpoint {path} cannot be read ({first[:200]}): the file is truncated, corrupt or not a "
            "PyTorch checkpoint; retrain it (`presist vis train ... --out PATH`) or copy it again"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        what = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise VisError(f"checkpoint {path} is not a PreSIST-Vis checkpoint (format {what!r}, expected {FORMAT!r}); "
                       "pass a file written by `presist vis train`")
    if doc.get("version") != VERSION:
        raise VisError(f"checkpoint {path} has version {doc.get('version')!r}; this build reads version {VERSION} "
                       "(retrain with this build)")
    for key in ("config", "target_stats", "model"):
        if key not in doc:
            raise VisError(f"checkpoint {path} lacks {key!r} (an incomplete file; retrain it)")
    return doc


def model_from_doc(doc: dict[str, Any], weights: str | None = None, where: str = "checkpoint") -> tuple[VisModel, TargetStats]:
    cfg_d = dict(doc["config"])
    if weights is not None:
        cfg_d["weights"] = str(weights)
    cfg = VisConfig.from_dict(cfg_d)
    model = VisModel(cfg)
    missing, unexpected = model.load_state_dict(doc["model"], strict=False)
    frozen = model.backbone_param_names()
    missing = [k for k in missing if k not in frozen]
    if missing or unexpected:
        raise VisError(f"{where}: weights do not fit the model its config describes "
                       f"(missing {missing[:5]}, unexpected {unexpected[:5]}); retrain it")
    st = doc["target_stats"]
    stats = TargetStats(tuple(st["mean"]), tuple(st["std"]))  # type: ignore[arg-type]
    return model, stats


def load_model(path: str | os.PathLike[str], weights: str | None = None) -> tuple[VisModel, TargetStats, dict[str, Any]]:
    """(model in eval mode on CPU, target stats, the checkpoint dict)."""
    doc = load_checkpoint(path)
    model, stats = model_from_doc(doc, weights, where=f"checkpoint {path}")
    model.eval()
    return model, stats, doc
