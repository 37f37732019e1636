"""The offline default PreSIST-Vis: a small random-init ViT trained here (no pretrained backbone).

No DINOv2 weights can be downloaded on the machines this project is built on, so the model that
``presist priors vis`` and ``presist demo`` use by default is the paper's "no pretrained backbone"
ablation at a CPU size: a 4-block ViT (patch 16, width 96) trained end to end on synthetic
stores of other seeds than the one it is evaluated on, with changes that make it learn the
contexts at all in CPU-minutes: the training balances the masks by target (log-q25 bin) and
jitters the images' colours, and the object query also sees the mask's own geometry (size and
place on the patch grid) and the ring of patch cells around it (neither is in the paper's
model). ``scripts/train_vis_default.py`` is the exact recipe of the shipped
``persistence/data/vis_default.pt``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_CHECKPOINT", "OFFLINE_BALANCE_LABEL", "OFFLINE_FINETUNE", "OFFLINE_LABEL", "OFFLINE_MODEL", "OFFLINE_TRAIN", "OFFLINE_VAL_IMAGES",
           "PRETRAIN_LABEL", "SHIPPED_STAGES", "TRAIN_SEEDS", "VAL_SEEDS"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "vis_default.pt"

OFFLINE_MODEL: dict[str, Any] = {
    "backbone": "vit_tiny_patch16_224",
    "pretrained": False,  # random init, honestly: the "no pretrained backbone" ablation
    "weights": None,
    "backbone_kwargs": {"depth": 4, "embed_dim": 96, "num_heads": 3},
    "image_size": (240, 320),
    "adapters": "full",  # a random backbone must be trained; LoRA on random weights learns little
    "heads": 4,
    "hidden": 128,
    "mask_geometry": True,  # the mask's size and place: what a from-scratch backbone cannot learn in minutes
    # The tokens of the cells around the mask (one cell, 16 px on the 240 x 320 input): with the
    # colour jitter below, shoppers on the held-out seed-0 store went from 5.6-48x too long-lived
    # to 2.6-4x, and items in a hand from 150-310x to 60-130x (CHANGELOG.md, 0.1.0: the offline model).
    "surround": 1,
}

OFFLINE_TRAIN: dict[str, Any] = {
    "lr": 1e-3,
    "warmup_steps": 50,
    "lr_schedule": "cosine",
    # Encoding the image is the cost, its masks are nearly free: 4 images x up to 64 masks per step.
    "batch_size": 256,
    "masks_per_image": 64,
    "instances_per_epoch": 8192,
    # 9600 steps, ~0.115 s of CPU each (1 thread; ~19 min): 60 epochs (1920 steps) were far from
    # converged (balanced validation loss 1.19 there, 0.70 after 180, 0.58 after 300, otherwise
    # the same recipe); on the held-out store carts went 18x -> 3.5x -> 2.3x too long-lived.
    "epochs": 300,
    "patience": 200,  # no early stop: the cosine lr is small at the end and the best epoch is kept
    # The kept epoch: the lowest balanced validation loss on a store never trained on (VAL_SEEDS).
    # Not the plain median |log q25 error|: 86 % of a store's masks are shelf stock, so it is shelf
    # stock's error, and the training mean (epoch 0) scores 0.15 on it while placing no other context.
    "select": "loss",
    # Shelf stock is 86 % of the masks: unbalanced, the fit predicts its ~1.4 days for everything.
    # 1.0 (every bin the same) places the rare contexts a bit better but shelf stock 2.6x short and
    # the priors' MAE / Brier worse than `table` (measured: CHANGELOG.md, 0.1.0).
    "balance": 0.75,
    # Every store has its own shirts, boxes and posters: without it the model remembers the few
    # training shoppers' colours (measured: CHANGELOG.md, 0.1.0).
    "color_jitter": 0.3,
    "channel_shuffle": 0.5,
}

# 0.2.0's recipe has two stages. Stage 1 is the 0.1.0 model: OFFLINE_TRAIN on PRETRAIN_LABEL
# labels, validated on random frames of the training stores (what 0.1.0 did; the shipped 0.1.0
# checkpoint is its result, bit for bit reproducible with this code). Stage 2 fine-tunes it with
# OFFLINE_FINETUNE on OFFLINE_LABEL labels of the same stores, validated on the VAL_SEEDS store.
# Why two stages: a from-scratch 300-epoch training on the remaining-life labels took > 10 h of
# this project's shared 2-core machine under a load of 8-9 (2.5 s per step; 0.115 s alone: stage
# 1's 300 epochs at a second training seed took 27 min of wall at a load of 1-3), the fine-tune 30
# epochs. scripts/train_vis_default.py --from-scratch trains stage 2's labels from random weights
# with OFFLINE_TRAIN (that comparison, not run yet).
PRETRAIN_LABEL = "oracle-context"
OFFLINE_FINETUNE: dict[str, Any] = {
    **OFFLINE_TRAIN,
    "lr": 3e-4,  # a third of the from-scratch peak: the features are there, the targets move
    "warmup_steps": 50,
    "epochs": 30,
    "patience": 200,
}

# The labels: `presist priors oracle`, the true remaining life at each image's time (what the paper
# predicts and `presist eval` scores); 0.1.0 trained on `oracle-context` (lifetimes from
# placement), which overstates the life left of objects whose lifetimes age. Either way the model is
# supervised on the synthetic generator's truth, and its card (checkpoint metadata) says so.
OFFLINE_LABEL = "oracle"
# The balance bins of stage 2: the oracle-context priors (each context's lifetime), so every context
# weighs as in 0.1.0, not each mask by how rare its own remaining life is. Binned by the label
# itself, the shelf items that happen to have little life left are upweighted and shelf stock as a
# whole was predicted about half its remaining life on the held-out store (0.48x; CHANGELOG.md);
# with these bins 0.62-0.69x over two training seeds (docs/vis.md).
OFFLINE_BALANCE_LABEL = "oracle-context"

# How many stages of the recipe the shipped checkpoint went through: 1, the 0.1.0 model on
# `oracle-context` labels. Stage 2 (the remaining-life fine-tune) is measured against it on a
# held-out store (docs/vis.md, docs/vis-adapt.md; two training seeds) and not shipped: it lowers
# the balanced validation loss but raises the median |ln q25 error| of the validation store's
# masks, and on the held-out store it gives better B-Acc and more of the inlier gain with worse
# Brier and MAE. `presist demo` trains this many stages when it must train its own model, so that
# it stands in for the shipped one.
SHIPPED_STAGES = 1

# Synthetic store seeds the shipped model is trained on; the demo evaluates on seed 0.
TRAIN_SEEDS = (1, 2, 3)
# The validation store (never trained on): early stopping on random frames of the training stores
# sees near-duplicates of its training frames. OFFLINE_VAL_IMAGES of its images, evenly spaced.
VAL_SEEDS = (4,)
OFFLINE_VAL_IMAGES = 80
