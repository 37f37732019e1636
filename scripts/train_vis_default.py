"""Train the offline default PreSIST-Vis model shipped as persistence/data/vis_default.pt.

The exact recipe: synthetic stores (default preset) of the seeds in
``persistence.vis.default.TRAIN_SEEDS`` (never the demo's seed 0), their ``OFFLINE_LABEL`` priors
of all images (``oracle``: the true remaining life at each image's time; why:
``mapping.priors_vis.offline_training_data``), validated on the store of ``VAL_SEEDS`` (at most
``OFFLINE_VAL_IMAGES`` of its images), the small random-init ViT of ``OFFLINE_MODEL`` trained with
``OFFLINE_TRAIN``. The model is supervised on the generator's truth, and its card says so.
Resumable (stores, priors and training each). Prints the wall and the CPU time of the training (on
a machine shared with other jobs, the CPU time is the cost). ``--label`` / ``--train-seed`` train
the comparisons of docs/vis.md (``oracle-context`` labels, a class-table teacher, a second seed).

    python scripts/train_vis_default.py [--work /tmp/vis_work] [--out persistence/data/vis_default.pt] [--threads 1]
        [--label oracle|oracle-context|table] [--train-seed N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    from presist.mapping.priors_vis import offline_training_data, train_on_datasets
    from presist.persistence.vis.default import (
        DEFAULT_CHECKPOINT,
        OFFLINE_LABEL,
        OFFLINE_MODEL,
        OFFLINE_TRAIN,
        OFFLINE_VAL_IMAGES,
        TRAIN_SEEDS,
        VAL_SEEDS,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/vis_work", help="stores and priors go here (reused by a rerun)")
    ap.add_argument("--out", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(TRAIN_SEEDS), help="training stores' seeds")
    ap.add_argument("--val-seeds", type=int, nargs="+", default=list(VAL_SEEDS), help="validation stores' seeds")
    ap.add_argument("--label", default=OFFLINE_LABEL, help=f"presist priors source of the labels (default {OFFLINE_LABEL})")
    ap.add_argument("--train-seed", type=int, help="the training's own seed (default: OFFLINE_TRAIN's)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest on a busy 2-core machine)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    datasets, priors = offline_training_data(args.seeds, args.work, args.label)
    val_d, val_p = offline_training_data(args.val_seeds, args.work, args.label)
    tcfg = dict(OFFLINE_TRAIN)
    if args.train_seed is not None:
        tcfg["seed"] = args.train_seed
    c0, load0 = time.process_time(), os.getloadavg()[0]
    res = train_on_datasets(datasets, priors, args.out, OFFLINE_MODEL, tcfg, val_datasets=val_d, val_priors=val_p,
                            val_max_images=OFFLINE_VAL_IMAGES)
    cpu = time.process_time() - c0
    kept = res.history[res.best_epoch]
    print(f"train_vis_default: {args.out}: kept epoch {res.best_epoch}/{res.epochs_run} (val loss {kept['val_loss']:.4f}, "
          f"median |log q25 err| {kept['val_median_abs_log_q25']:.3f}; epoch 0: {res.history[0]['val_loss']:.4f}, "
          f"{res.history[0]['val_median_abs_log_q25']:.3f}), "
          f"training {res.seconds:.0f} s wall / {cpu:.0f} s CPU (load average {load0:.1f} -> {os.getloadavg()[0]:.1f}), "
          f"total {time.perf_counter() - t0:.0f} s, {Path(args.out).stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
