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

EPILOG = """\
examples:
  biloc evaluate --model runs/teacher/best.safetensors --bags sim/test_0 sim/test_1 --out eval/teacher
  biloc evaluate --model runs/biloc --bags sim/test_0 --train-bags sim/train_0 sim/train_1 --out eval/biloc -k 8
  biloc evaluate --model deploy/biloc.safetensors --bags nclt/2012-02-12 --frame sensor --out eval/nclt
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", required=True, help="training checkpoint, run directory, model file or deploy file (biloc export)"
    )
    p.add_argument("--bags", nargs="+", required=True, help="test bags (one sequence each)")
    p.add_argument("--train-bags", nargs="+", default=None, help="training bags (seen/novel split and baselines)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("-k", "--hypotheses", type=int, default=None, help="K hypotheses per window (default: model's)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default: the model's)")
    p.add_argument(
        "--x0-clip", type=float, default=None, help="DDIM x0 clamp in training stds (default: the model's; 0 = off)"
    )
    p.add_argument("--frame", choices=("base_link", "sensor"), default="base_link", help="pose frame scored")
    p.add_argument("--cache-dir", default=None, help="frame cache directory (default OUT/cache)")
    p.add_argument("--seen-radius", type=float, default=5.0, help="seen/novel radius in metres")
    p.add_argument("--seen-heading", type=float, default=30.0, help="seen/novel heading tolerance in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed of the diffusion samples")
    p.add_argument("--batch-size", type=int, default=32, help="frames / windows per forward pass")
    p.add_argument("--cloud-topic", default=None)
    p.add_argument("--pose-topic", default=None)
    p.add_argument("--no-plots", action="store_true", help="skip the plots")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto")


def run(args: argparse.Namespace) -> int:
    import os

    import torch

    from biloc_core.evaluate import evaluate_model, markdown_table

    if args.threads:
        torch.set_num_threads(args.threads)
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
        progress=lambda msg: print(msg, flush=True),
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
