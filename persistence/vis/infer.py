"""Inference: each image encoded once, all its masks batched; CUDA when present."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from presist.persistence.vis.checkpoint import file_sha1, load_model
from presist.persistence.vis.data import VisImage, prepare_image
from presist.persistence.vis.model import TargetStats, VisError, VisModel, decode

__all__ = ["Prediction", "VisPredictor"]


@dataclass
class Prediction:
    mask_ids: np.ndarray  # (M,)
    q25: np.ndarray  # (M,) seconds
    q75: np.ndarray  # (M,) seconds, > q25
    confidence: np.ndarray  # (M,) in (0, 1)


class VisPredictor:
    """A trained PreSIST-Vis model ready to predict; ``weights`` overrides the backbone file's path."""

    def __init__(self, checkpoint: str | os.PathLike[str], weights: str | None = None, device: str | None = None):
        self.model: VisModel
        self.stats: TargetStats
        self.model, self.stats, self.doc = load_model(checkpoint, weights)
        # The frozen pretrained backbone is not in the checkpoint: its weights file is part of the
        # model, and another file under the same name would silently predict something else.
        self.weights_sha1: str | None = None
        if self.model.cfg.pretrained and self.model.cfg.weights:
            self.weights_sha1 = file_sha1(self.model.cfg.weights)
            want = (self.doc.get("card") or {}).get("backbone_weights_sha1")
            if want and want != self.weights_sha1:
                raise VisError(f"checkpoint {checkpoint} was trained with backbone weights of SHA-1 {want[:16]}, but "
                               f"{self.model.cfg.weights} has {self.weights_sha1[:16]}: pass the weights file it was "
                               "trained with (--weights PATH)")
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model.to(self.device)
        self.checkpoint = str(checkpoint)

    @property
    def config(self) -> Any:
        return self.model.cfg

    def prepare(self, name: str, image: np.ndarray, label_map: np.ndarray, mask_ids: np.ndarray) -> VisImage:
        return prepare_image(name, image, label_map, mask_ids, self.model.cfg.image_size, self.model.patch,
                             keep_labels=self.model.cfg.masked_only)

    @torch.no_grad()
    def predict_prepared(self, im: VisImage) -> Prediction:
        img = torch.from_numpy(im.image).to(self.device)
        w = torch.from_numpy(im.weights).to(self.device)
        labels = None if im.labels is None else torch.from_numpy(im.labels).to(self.device)
        boxes = None if im.boxes is None else torch.from_numpy(im.boxes).to(self.device)
        out = self.model.forward_image(img, w, labels, torch.from_numpy(im.mask_ids).to(self.device),
                                       boxes).float().cpu()
        q25, q75 = decode(out[:, :2], self.stats)
        conf = torch.sigmoid(out[:, 2].double()).numpy()
        return Prediction(im.mask_ids.copy(), q25, q75, conf)

    def predict(self, name: str, image: np.ndarray, label_map: np.ndarray, mask_ids: np.ndarray) -> Prediction:
        """One RGB image (H, W, 3) uint8, its instance ids (H, W) and the ids to predict."""
        return self.predict_prepared(self.prepare(name, image, label_map, mask_ids))
