"""Score recorded pose estimates against a bag's ground truth: errors, baselines and covariance calibration.

ESTIMATES is a bag or a folder of bags with the localizer's output (PoseWithCovarianceStamped on --topic, default
/pose; the K hypotheses as a PoseArray on /pose_hypotheses when recorded), as the `record` executable, `ros2 bag
record` or `biloc localize` write them; PoseStamped / Odometry estimates are read too. Each estimate is scored
against TRUTH's ground truth (/ground_truth, else its only pose topic) interpolated to the estimate's stamp;
estimates outside the truth's time range are dropped and counted. Errors: position |t^ - t| (m, 3D), orientation
2 arccos|<q, q^>| (deg). Rows: the published pose, hypothesis 0 (when recorded) and, with --train-bags, the mean
training pose and Scan Context retrieval (queries: TRUTH's clouds at the estimates' stamps) with the seen / novel
split and the rows by training passes. Calibration of the messages' 6x6 covariance (ROS's order: x, y, z, rotation
about the map's fixed X, Y, Z): NEES and the shares inside the 1- and 2-sigma ellipsoids (translation 3D, x-y 2D,
rotation 3D, pose 6D) against chi-square. OUT receives results.md, results.json, predictions/<truth>.npz|csv
(evaluate's format), predictions/<truth>_estimates.csv (covariance diagonal and NEES per stamp) and plots/
(trajectory, error CDF).
"""

from __future__ import annotations

import argparse

EPILOG = """\
examples:
  biloc score --estimates loc/test_00/estimates --truth data/tiny/test_00 --out score/test_00
  biloc score --estimates loc/test_00/estimates --truth data/tiny/test_00 --train-bags data/tiny/train_00 \
      --out score/test_00_baselines
  biloc score --estimates localize_out/estimates --truth nclt/2012-02-12 --topic /pose --no-plots --out s
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--estimates", required=True, help="bag, or folder of bags, holding the recorded estimates")
    p.add_argument("--truth", required=True, help="bag with the drive's ground truth (and its clouds)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--topic", default="/pose", help="estimates topic (default /pose)")
    p.add_argument(
        "--hypotheses-topic",
        default="/pose_hypotheses",
        help="PoseArray of the K hypotheses, used where recorded ('' to ignore; default /pose_hypotheses)",
    )
    p.add_argument("--truth-topic", default=None, help="ground-truth pose topic (default /ground_truth, else the only)")
    p.add_argument("--train-bags", nargs="+", default=None, help="training bags (baselines, seen/novel, passes)")
    p.add_argument("--cloud-topic", default=None, help="cloud topic of the truth and training bags (default: the only)")
    p.add_argument("--seen-radius", type=float, default=5.0, help="seen/novel radius in metres")
    p.add_argument("--seen-heading", type=float, default=30.0, help="seen/novel heading tolerance in degrees")
    p.add_argument("--max-gap", type=float, default=0.5, help="largest truth gap (s) to interpolate across")
    p.add_argument("--no-plots", action="store_true", help="skip the plots")


def run(args: argparse.Namespace) -> int:
    import os

    from biloc_core.evaluate import markdown_table
    from biloc_core.score import score_estimates

    sc = score_estimates(
        args.estimates,
        args.truth,
        args.out,
        topic=args.topic,
        hypotheses_topic=args.hypotheses_topic or None,
        truth_topic=args.truth_topic,
        train_bags=args.train_bags,
        cloud_topic=args.cloud_topic,
        seen_radius_m=args.seen_radius,
        seen_heading_deg=args.seen_heading,
        max_gap_s=args.max_gap,
        progress=lambda msg: print(msg, flush=True),
    )
    if not args.no_plots:
        from biloc_core.cli.plots import error_cdf_plot, trajectory_plot

        plots = os.path.join(args.out, "plots")
        os.makedirs(plots, exist_ok=True)
        p = sc.published
        trajectory_plot(p, os.path.join(plots, f"trajectory_{p.name}.png"), title=f"{p.name}: {args.topic}")
        error_cdf_plot([p], os.path.join(plots, "error_cdf.png"))
    c = sc.info["counts"]
    print(
        f"{c['scored']} of {c['messages']} estimates scored ({c['other_frames']} in other frames, "
        f"{c['duplicate_stamps']} repeated stamps, "
        f"{c['outside_truth_range']} outside the truth's range, {c['across_truth_gap']} across truth gaps dropped)"
    )
    print(markdown_table(sc.rows), end="")
    if sc.calibration:
        t, r = sc.calibration["translation_3d"], sc.calibration["rotation_3d"]
        print(
            f"calibration: mean NEES t {t['mean_nees']:.2f} (3), r {r['mean_nees']:.2f} (3); in 1 / 2 sigma t "
            f"{t['share_1sigma']:.2f} / {t['share_2sigma']:.2f} (0.20 / 0.74)"
        )
    print(f"written to {args.out}")
    return 0
