"""Train the offline default PreSIST-Vis model shipped as persistence/data/vis_default.pt.

The exact recipe (``persistence.vis.default``), in two stages on synthetic stores (default preset)
of the seeds in ``TRAIN_SEEDS`` (never the demo's seed 0); the shipped checkpoint went through
``SHIPPED_STAGES`` of them (1: the 0.1.0 model; ``--stages 2`` adds the remaining-life fine-tune,
measured against it in docs/vis.md):

1. the 0.1.0 model: the small random-init ViT of ``OFFLINE_MODEL`` trained with ``OFFLINE_TRAIN``
   on ``PRETRAIN_LABEL`` (``oracle-context``) priors of all images, validated on random frames
   of the training stores, as 0.1.0 was (``--init CKPT`` skips it: the 0.1.0 checkpoint is its
   result);
2. fine-tuned with ``OFFLINE_FINETUNE`` on ``OFFLINE_LABEL`` (``oracle``: the true remaining life
   at each image's time; why: ``mapping.priors_vis.offline_training_data``) priors of the same
   stores, validated on the store of ``VAL_SEEDS`` (at most ``OFFLINE_VAL_IMAGES`` images).

Both labels are the generator's truth: the model is not zero-shot, and its card says so.
``--from-scratch`` trains ``--label`` from random weights with ``OFFLINE_TRAIN`` and the
validation store instead (the comparison of docs/vis.md not run yet: as long as stage 1, 27 min
of wall on one thread at a load of 1-3, more than ten hours under a load of 8-9). ``--label`` / ``--train-seed`` train the comparisons of docs/vis.md (the ``oracle-context``
control, a second seed). Resumable (stores, priors and each training). Prints the wall and the
CPU time (on a machine shared with other jobs, the CPU time is the cost).

    python scripts/train_vis_default.py [--work /tmp/vis_work] [--out persistence/data/vis_default.pt] [--threads 1]
        [--stages 1|2] [--init STAGE1.pt | --from-scratch] [--label oracle|oracle-context|table] [--train-seed N]
    python scripts/train_vis_default.py --write-card persistence/data/vis_default.pt [--work W]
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
    from presist.mapping.priors_vis import train_offline, write_offline_card
    from presist.persistence.vis.default import DEFAULT_CHECKPOINT, OFFLINE_LABEL, SHIPPED_STAGES, TRAIN_SEEDS, VAL_SEEDS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/vis_work", help="stores, priors and stage 1 go here (reused by a rerun)")
    ap.add_argument("--out", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--seeds", type=int, nargs="+", default=list(TRAIN_SEEDS), help="training stores' seeds")
    ap.add_argument("--val-seeds", type=int, nargs="+", default=list(VAL_SEEDS), help="validation stores' seeds")
    ap.add_argument("--label", default=OFFLINE_LABEL, help=f"presist priors source of stage 2's labels (default {OFFLINE_LABEL})")
    ap.add_argument("--train-seed", type=int, help="stage 2's own seed (default: the recipe's)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--init", metavar="STAGE1", help="stage 1's checkpoint (default: train it into WORK/stage1.pt)")
    g.add_argument("--from-scratch", action="store_true", help="one stage: --label from random weights, OFFLINE_TRAIN")
    ap.add_argument("--balance-by-label", action="store_true",
                    help="balance stage 2's masks by their own labels' bins, not OFFLINE_BALANCE_LABEL's (the ablation)")
    ap.add_argument("--stages", type=int, choices=(1, 2),
                    help=f"1: stage 1 only, the shipped checkpoint's recipe; 2: both (default: {SHIPPED_STAGES}, "
                         "2 with --init or --from-scratch)")
    ap.add_argument("--write-card", metavar="CKPT",
                    help="write the stage-1 model card (labels, the --seeds stores made in --work) into CKPT, "
                         "made before cards (the shipped 0.1.0 file), and stop; its weights stay")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest on a busy 2-core machine)")
    args = ap.parse_args(argv)
    if args.write_card:
        write_offline_card(args.write_card, args.work, args.seeds)
        return 0
    stages = args.stages or (2 if args.init or args.from_scratch else SHIPPED_STAGES)
    import torch

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    c0, load0 = time.process_time(), os.getloadavg()[0]
    res = train_offline(args.work, args.out, args.seeds, args.val_seeds, args.label, args.init, args.from_scratch,
                        args.train_seed, balance_label=None if args.balance_by_label else "", stages=stages)
    cpu = time.process_time() - c0
    kept = res.history[res.best_epoch]
    print(f"train_vis_default: {args.out}: kept epoch {res.best_epoch}/{res.epochs_run} (val loss {kept['val_loss']:.4f}, "
          f"median |log q25 err| {kept['val_median_abs_log_q25']:.3f}; epoch 0: {res.history[0]['val_loss']:.4f}, "
          f"{res.history[0]['val_median_abs_log_q25']:.3f}), last stage {res.seconds:.0f} s wall; "
          f"{cpu:.0f} s CPU in all (load average {load0:.1f} -> {os.getloadavg()[0]:.1f}), "
          f"total {time.perf_counter() - t0:.0f} s, {Path(args.out).stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
