"""Evaluate a trained localizer on test bags: per-sequence errors, baselines, calibration, plots, predictions.

For every test bag: mean and median position error (m, 3D) and orientation error (deg, 2 arccos|<q, q^>|) of the
newest frame of every window, with K = 1 (as the paper) and the K-hypothesis mean. With the training data (from
--train-bags, else the bag paths recorded in the model): the seen / novel split (a training pose within 5 m and
30 deg heading) and two baselines in the same table, the mean training pose and Scan Context retrieval over the
training frames. With K > 1: calibration of the hypotheses' covariance (share inside the 1- and 2-sigma
ellipsoids, mean NEES). OUT receives results.md, results.json, table.json (the paper's table format),
calibration.json, predictions/<bag>.npz|csv and plots/ (trajectories, error CDF).
"""

from __future__ import annotations

import argparse
import os

from biloc_core.cli.argtypes import nonnegative_float, positive_float, positive_int

EPILOG = """\
examples:
  biloc evaluate --model runs/tiny_teacher/best.safetensors --bags data/tiny/test_00 --out eval/tiny_teacher_best
  biloc evaluate --model runs/tiny_biloc --bags data/tiny/test_00 --train-bags data/tiny/train_00 \
      --out eval/tiny_biloc_k8 -k 8
  biloc evaluate --model models/tiny_biloc.deploy.safetensors --bags data/tiny/test_00 --frame sensor \
      --out eval/tiny_biloc_deploy
  biloc evaluate --model runs/tiny_biloc --bags data/tiny/test_00 --out eval/tiny_biloc --overwrite   # again
"""

#: What an evaluation writes into OUT (the frame cache, OUT/cache, is not among them: it is reused).
RESULT_ENTRIES = ("results.json", "results.md", "table.json", "calibration.json", "predictions", "plots")

INTERRUPTED = (
    "the frame cache built so far is kept; run the same command again (it reuses the cache; add --overwrite if "
    "OUT already got its results.json)"
)


def clear_evaluation(out: str, overwrite: bool) -> bool:
    """Refuse an OUT holding another evaluation (its results.json) unless ``overwrite``; with it, remove what an
    evaluation wrote (:data:`RESULT_ENTRIES`), so no predictions or plots of other bags stay beside the new ones.
    True when something was removed."""
    import shutil

    from biloc_core.errors import ConfigError

    if not os.path.exists(os.path.join(out, "results.json")):
        return False
    if not overwrite:
        raise ConfigError(
            f"--out {out!r} already holds an evaluation (results.json); choose another --out, or pass --overwrite "
            "to replace it"
        )
    for name in RESULT_ENTRIES:
        path = os.path.join(out, name)
        if os.path.isdir(path):
            shutil.rmtree(path)
        elif os.path.exists(path):
            os.remove(path)
    return True


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", required=True, help="training checkpoint, run directory, model file or deploy file (biloc export)"
    )
    p.add_argument("--bags", nargs="+", required=True, help="test bags (one sequence each)")
    p.add_argument("--train-bags", nargs="+", default=None, help="training bags (seen/novel split and baselines)")
    p.add_argument("--out", required=True, help="output directory (must not hold another evaluation)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the evaluation already in --out (its tables, predictions and plots; the frame cache is kept)",
    )
    p.add_argument(
        "-k", "--hypotheses", type=positive_int, default=None, help="K hypotheses per window (default: model's)"
    )
    p.add_argument("--steps", type=positive_int, default=None, help="DDIM steps (default: the model's)")
    p.add_argument(
        "--x0-clip",
        type=nonnegative_float,
        default=None,
        help="DDIM x0 clamp in training stds (default: the model's; 0 = off)",
    )
    p.add_argument("--frame", choices=("base_link", "sensor"), default="base_link", help="pose frame scored")
    p.add_argument("--cache-dir", default=None, help="frame cache directory (default OUT/cache)")
    p.add_argument("--seen-radius", type=positive_float, default=5.0, help="seen/novel radius in metres")
    p.add_argument("--seen-heading", type=positive_float, default=30.0, help="seen/novel heading tolerance in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed of the diffusion samples")
    p.add_argument("--batch-size", type=positive_int, default=32, help="frames / windows per forward pass")
    p.add_argument("--cloud-topic", default=None)
    p.add_argument("--pose-topic", default=None)
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--no-progress", action="store_true", help="no progress lines (one per stage and bag)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch intra-op threads")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto")


def run(args: argparse.Namespace) -> int:
    import sys

    import torch

    from biloc_core.bags.reader import require_clouds
    from biloc_core.cli.outputs import output_folder
    from biloc_core.evaluate import evaluate_model, markdown_table
    from biloc_core.inference.loader import file_format, resolve_checkpoint

    if args.threads:
        torch.set_num_threads(args.threads)
    output_folder(args.out)
    file_format(resolve_checkpoint(args.model))  # a missing or unreadable model is refused before OUT is touched
    for bag in (args.bags or []) + (args.train_bags or []):
        require_clouds(bag, args.cloud_topic, choose=False)  # so is a bag without clouds (the model names its topic)
    if clear_evaluation(args.out, args.overwrite):
        print(f"biloc evaluate: replaced the evaluation in {args.out} (--overwrite)", file=sys.stderr)
    ev = evaluate_model(
        args.model,
        args.bags,
        args.out,
        train_bags=args.train_bags,
        hypotheses=args.hypotheses,
        ddim_steps=args.steps,
        x0_clip=args.x0_clip,
        frame=args.frame,
        cache_dir=args.cache_dir,
        seen_radius_m=args.seen_radius,
        seen_heading_deg=args.seen_heading,
        seed=args.seed,
        batch_size=args.batch_size,
        cloud_topic=args.cloud_topic,
        pose_topic=args.pose_topic,
        progress=None if args.no_progress else lambda msg: print(msg, flush=True),
        device=args.device,
    )
    if not args.no_plots:
        from biloc_core.cli.plots import error_cdf_plot, trajectory_plot

        plots = os.path.join(args.out, "plots")
        os.makedirs(plots, exist_ok=True)
        for p in ev.predictions:
            trajectory_plot(p, os.path.join(plots, f"trajectory_{p.name}.png"))
        error_cdf_plot(ev.predictions, os.path.join(plots, "error_cdf.png"))
    print(markdown_table(ev.rows), end="")
    print(f"written to {args.out}")
    return 0
