"""Train a localizer from ROS bags: the teacher stage or a student stage, as a recipe says.

The recipe (config/*.yaml) names the bags, the model preset, the optimisation and, for students, the auxiliary
objective and the teacher run it distils from. RUN_DIR receives config.yaml (the recipe as used), git.json (the
code's commit), metrics.jsonl (per step and per epoch), checkpoint.safetensors (every epoch) and best.safetensors
(lowest validation position error). Bags are preprocessed once into a frame cache (data.cache_dir, default
RUN_DIR/cache). Multi-process training: launch with torchrun; the global batch is train.batch_size.
"""

from __future__ import annotations

import argparse

EPILOG = """\
examples:
  biloc train --config config/simtown.yaml --out runs/teacher
  biloc train --config config/simtown.yaml --out runs/bhvit --set train.stage=student --set model.preset=bhvit-t
  biloc train --config config/simtown.yaml --out runs/biloc --set train.stage=student \\
      --set model.preset=biloc-t --set aux.enabled=true --set train.teacher=runs/teacher
  biloc train --config config/nclt.yaml --out runs/nclt --bags data/nclt/2012-01-22 data/nclt/2012-02-02
  biloc train --config config/simtown.yaml --out runs/teacher --resume      # continue after a kill
  torchrun --nproc_per_node 4 --no-python biloc train --config config/oxford.yaml --out runs/ox
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="recipe YAML (config/simtown.yaml, oxford.yaml, nclt.yaml)")
    p.add_argument("--out", required=True, help="run directory (results folder)")
    p.add_argument("--bags", nargs="+", default=None, help="training bags, replacing the recipe's data.bags")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument(
        "--set", action="append", default=[], metavar="NAME=VALUE", help="override a recipe value (repeatable)"
    )
    p.add_argument("--epochs-now", type=int, default=None, help="stop after this many epochs of this call")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from biloc_core.config import load_config
    from biloc_core.train import train

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.set)
    bar = None

    def on_step(rec: dict) -> None:
        nonlocal bar
        if args.no_progress:
            return
        if bar is None:
            bar = tqdm(desc=f"{cfg.name} {cfg.train.stage}", unit="step", dynamic_ncols=True)
        bar.update(1)
        post = {"ep": rec["epoch"], "loss": f"{rec['loss']:.3f}", "win/s": f"{rec['windows_per_s']:.1f}"}
        if "aux_grad_ratio" in rec:
            post["aux/loc"] = f"{rec['aux_grad_ratio']:.2f}"
        bar.set_postfix(post)

    cache_bar = tqdm(desc="frame cache", unit="scan", dynamic_ncols=True, disable=args.no_progress)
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
    return 0
