"""Train a localizer from ROS bags: the teacher stage or a student stage, as a recipe says.

The recipe (config/*.yaml) names the bags, the model preset, the optimisation and, for students, the auxiliary
objective and the teacher run it distils from. --data DIR takes the training and validation bags from the
splits.yaml that `biloc simulate` or `biloc convert` wrote into DIR. Paths given on the command line (--data,
--bags, --out and path values of --set: data.bags, data.val_bags, data.cache_dir, train.teacher) resolve from the
working directory; relative paths inside the recipe file resolve from the file's folder. The recipe's
model.preset_overrides apply only to the preset they name, so a student chosen with --set model.preset=... does not
inherit the teacher's backbone settings.

RUN_DIR receives config.yaml (the recipe as used), git.json (the code's commit), metrics.jsonl (per step and per
epoch), checkpoint.safetensors (every epoch) and best.safetensors (lowest validation position error). Bags are
preprocessed once into a frame cache (data.cache_dir, default RUN_DIR/cache). After a kill, the same command with
--resume continues from the last checkpoint and reproduces the uninterrupted run. Multi-process training: launch
with torchrun; the global batch is train.batch_size.
"""

from __future__ import annotations

import argparse
import os
import sys

from biloc_core.cli.argtypes import positive_int

EPILOG = """\
examples:
  biloc simulate --preset tiny --out data/tiny                                        # the quick start's data
  biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_teacher      # teacher, ~1 min
  biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_biloc --set train.stage=student \\
      --set model.preset=biloc-t --set aux.enabled=true --set train.teacher=runs/tiny_teacher
  biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_bhvit --set train.stage=student \\
      --set model.preset=bhvit-t --epochs-now 1
  biloc train --config config/tiny.yaml --data data/tiny --out runs/tiny_bhvit --set train.stage=student \\
      --set model.preset=bhvit-t --resume                  # continue after a kill or --epochs-now
  biloc train --config config/simtown.yaml --data data/simtown-standard --out runs/teacher   # the CPU benchmark
  biloc train --config config/nclt.yaml --out runs/nclt --bags data/nclt/2012-01-22 data/nclt/2012-02-02
  torchrun --nproc_per_node 4 --no-python biloc train --config config/oxford.yaml --out runs/ox
"""


def interrupted(args: argparse.Namespace) -> str:
    """How to continue after Ctrl-C (the top-level handler prints it)."""
    return (
        f"the last checkpoint in {args.out} is intact; continue with the same command"
        + ("" if args.resume else " plus --resume")
        + " (the interrupted epoch is repeated and the losses equal an uninterrupted run's)"
    )


INTERRUPTED = interrupted


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", required=True, help="recipe YAML (config/tiny.yaml, simtown.yaml, oxford.yaml, nclt.yaml)"
    )
    p.add_argument("--out", required=True, help="run directory (results folder)")
    p.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="folder with a splits.yaml (biloc simulate / convert output): its train and validation bags replace "
        "the recipe's data.bags and data.val_bags",
    )
    p.add_argument("--bags", nargs="+", default=None, help="training bags, replacing the recipe's data.bags")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="override a recipe value (repeatable)"
    )
    p.add_argument("--epochs-now", type=positive_int, default=None, help="stop after this many epochs of this call")
    p.add_argument("--threads", type=positive_int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    import torch

    from biloc_core.checkpoint import CHECKPOINT, read_metadata
    from biloc_core.cli.outputs import output_folder
    from biloc_core.cli.progress import progress_bar
    from biloc_core.config import load_config
    from biloc_core.train import recipe_warnings, train

    if args.threads:
        torch.set_num_threads(args.threads)
    output_folder(args.out)
    cfg = load_config(args.config, args.set, data_dir=args.data)
    for text in recipe_warnings(cfg):
        print(f"biloc train: warning: {text}", file=sys.stderr)
    ckpt = os.path.join(args.out, CHECKPOINT)
    if args.resume and not os.path.isfile(ckpt):
        print(f"biloc train: {args.out} holds no checkpoint yet; starting a new run there", file=sys.stderr)
    bar = None

    def on_step(rec: dict) -> None:
        nonlocal bar
        if args.no_progress:
            return
        if bar is None:
            bar = progress_bar(desc=f"{cfg.name} {cfg.train.stage}", unit="step")
        bar.update(1)
        post = {"ep": rec["epoch"], "loss": f"{rec['loss']:.3f}", "win/s": f"{rec['windows_per_s']:.1f}"}
        if "aux_grad_ratio" in rec:
            post["aux/loc"] = f"{rec['aux_grad_ratio']:.2f}"
        bar.set_postfix(post)

    cache_bar = progress_bar(args.no_progress, desc="frame cache", unit="scan")
    try:
        res = train(
            cfg,
            args.out,
            bags=args.bags,
            resume=args.resume,
            on_step=on_step,
            stop_after_epochs=args.epochs_now,
            on_cache=cache_bar.update,
        )
    finally:
        cache_bar.close()
        if bar is not None:
            bar.close()
    best = f", best validation position error {res.best_val_t_m:.2f} m" if res.best_val_t_m is not None else ""
    print(f"{res.run_dir}: {res.epochs_done} epochs, {res.global_step} steps{best}")
    if args.resume and not res.last_metrics and os.path.isfile(ckpt):
        done = read_metadata(ckpt).get("progress", {}).get("epochs_done")
        if done is not None and done >= cfg.train.epochs:
            print(
                f"biloc train: {args.out} had already finished its {done} epochs (train.epochs); nothing to do. A run "
                "is not extended in place (its learning-rate schedule spans train.epochs): to train longer, start a "
                "new run into another --out with --set train.epochs=N",
                file=sys.stderr,
            )
    return 0
