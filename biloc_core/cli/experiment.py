"""Run the BiLoc comparison on sim-town as one resumable plan, and rebuild its RESULTS.md from stored predictions.

`paper`: generates sim-town into DIR/data when missing, trains the teacher and the seed-0 BHViT student, runs the
pilot on the validation drives (DIR/pilot.json: teacher beats Scan Context retrieval, retrieval beats the mean
pose, BHViT's error >= 1.3x the teacher's; a failed pilot stops the plan unless --force), then trains ReActNet,
BinaryViT and the BHViT / BiLoc pair over --seeds seeds (and, with --ablation, the lambda1 / lambda2 grid), each
evaluated on the test drives with the training drives as --train-bags. Finished steps are skipped, an interrupted
training run resumes from its last checkpoint: run the same command again after a kill.

`results`: DIR's test predictions -> markdown (accuracy with seed spread, baselines, cost table, ablation,
trajectory plots, deviations from the paper), stamped with the git commit.
"""

from __future__ import annotations

import argparse

from biloc_core.cli.argtypes import positive_int

#: ``--help`` examples of each action (``biloc experiment paper --help``); ``biloc experiment --help`` shows all.
EXAMPLES = {
    "paper": [
        "biloc experiment paper --preset standard --out exp/standard --dry-run   # the plan: done / partial / pending",
        "biloc experiment paper --preset standard --out exp/standard             # run (again after a kill: resumes)",
        "biloc experiment paper --preset standard --out exp/standard --only teacher bhvit_s0   # pilot part only",
        "biloc experiment paper --preset standard --out exp/standard --ablation --only biloc_l1_0.4_l2_0.05",
    ],
    "results": ["biloc experiment results --out exp/standard --markdown docs/RESULTS.md"],
}


def examples(*names: str) -> str:
    """The ``examples:`` epilog of the actions ``names``."""
    return "examples:\n" + "".join(f"  {line}\n" for n in names for line in EXAMPLES[n])


EPILOG = examples(*EXAMPLES)
NESTED = "action"
INTERRUPTED = (
    "finished steps are kept and the interrupted training run resumes from its last checkpoint; run the same "
    "command again to continue"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    a = sub.add_parser(
        "paper",
        help="plan / run the comparison (resumable)",
        epilog=examples("paper"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    a.add_argument("--preset", choices=("tiny", "small", "standard"), default="standard", help="sim-town preset")
    a.add_argument("--out", required=True, help="experiment directory")
    a.add_argument("--seeds", type=positive_int, default=3, help="seeds of the BHViT / BiLoc pair")
    a.add_argument("--only", nargs="+", default=None, metavar="NAME", help="these runs / steps (and dependencies)")
    a.add_argument("--ablation", action="store_true", help="also the lambda1 / lambda2 ablation runs")
    a.add_argument("--dry-run", action="store_true", help="print the plan and what is done / pending; run nothing")
    a.add_argument("--force", action="store_true", help="go on after a failed pilot")
    a.add_argument("--config", default=None, help="base recipe (default: config/simtown.yaml of this checkout)")
    a.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override for every run")
    a.add_argument("--threads", type=positive_int, default=None, help="torch intra-op threads")
    a.add_argument("--no-progress", action="store_true", help="no progress bars")
    r = sub.add_parser(
        "results",
        help="rebuild the results markdown from the stored predictions",
        epilog=examples("results"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("--out", required=True, help="experiment directory")
    r.add_argument("--markdown", default=None, help="markdown file to write (default DIR/RESULTS.md)")
    r.add_argument("--no-costs", action="store_true", help="leave out the cost table (it builds every model)")


def _default_recipe() -> str:
    from pathlib import Path

    from biloc_core.errors import ConfigError

    path = Path(__file__).resolve().parents[2] / "config" / "simtown.yaml"
    if not path.exists():
        raise ConfigError(f"no default recipe at {path}; pass --config config/simtown.yaml")
    return str(path)


def run(args: argparse.Namespace) -> int:
    import json

    if args.action == "results":
        return _results(args)
    from biloc_core.experiment import (
        build_plan,
        default_backend,
        estimate_minutes,
        execute,
        select,
        step_status,
        train_frames,
    )

    plan = build_plan(args.out, args.preset, seeds=args.seeds, ablation=True, extra=args.set)
    steps = select(plan, args.only, include_optional=args.ablation)
    if args.dry_run:
        frames, counted = train_frames(plan)
        print(f"plan: sim-town {args.preset}, {len(steps)} of {len(plan.steps)} steps selected, in {plan.out}")
        total = 0.0
        for s in plan.steps:
            mark = "*" if s in steps else " "
            est = estimate_minutes(plan, s, frames)
            if est is not None and s in steps and step_status(plan, s) != "done":
                total += est
            est_s = f"~{est:.0f} min" if est is not None else ""
            status = step_status(plan, s)
            if s.kind == "pilot" and status == "done":
                status = "passed" if json.loads((plan.out / "pilot.json").read_text())["passed"] else "FAILED"
            print(f"{mark} {status:<8} {s.group:<9} {s.name:<36} {est_s:>9}  {' '.join(s.overrides)}")
        how = "counted in splits.yaml" if counted else "nominal, no data yet"
        print("* = selected; statuses: done (skipped), partial (resumes), pending")
        print(
            f"estimated training time of the selected unfinished runs: ~{total / 60:.1f} h ({frames} training "
            f"frames, {how}; windows/s of docs/BENCHMARKS.md, batch 16; validation and evaluation not included)"
        )
        return 0
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    recipe = args.config or _default_recipe()

    def on_step(step, action: str) -> None:
        print(f"[{action}] {step.name}", flush=True)

    last_epoch: list[int] = [-1]

    def on_train_step(rec: dict) -> None:
        if not args.no_progress and rec["epoch"] != last_epoch[0]:
            last_epoch[0] = rec["epoch"]
            print(f"  epoch {rec['epoch']}: loss {rec['loss']:.3f}, {rec['windows_per_s']:.1f} windows/s", flush=True)

    backend = default_backend()
    backend.plots = _plots
    done = execute(
        plan,
        steps,
        recipe,
        backend=backend,
        force=args.force,
        on_step=on_step,
        train_kwargs={"on_step": on_train_step},
        eval_kwargs={"progress": lambda msg: print(f"  {msg}", flush=True)},
    )
    ran = sum(v != "skipped" for v in done.values())
    print(f"{plan.out}: {ran} steps run, {len(done) - ran} skipped; pilot: {plan.out / 'pilot.json'}")
    return 0


def _plots(ev, plots) -> None:
    """Trajectory and error-CDF plots of one evaluation (as `biloc evaluate` draws them)."""
    import os

    from biloc_core.cli.plots import error_cdf_plot, trajectory_plot

    os.makedirs(plots, exist_ok=True)
    for p in ev.predictions:
        trajectory_plot(p, os.path.join(plots, f"trajectory_{p.name}.png"))
    error_cdf_plot(ev.predictions, os.path.join(plots, "error_cdf.png"))


def _results(args: argparse.Namespace) -> int:
    import json
    import os
    from pathlib import Path

    from biloc_core.results import METHOD_PRESETS, build_results, cost_rows
    from biloc_core.run_folder import git_description

    exp = Path(args.out)
    md = Path(args.markdown) if args.markdown else exp / "RESULTS.md"
    git = git_description()
    commit = git["commit"] and (git["commit"] + (" (dirty)" if git["dirty"] else ""))
    costs = None if args.no_costs else cost_rows(list(METHOD_PRESETS.values()))
    res = build_results(exp, md, commit, costs)
    with open(os.path.join(exp, "results.json"), "w", encoding="utf-8") as fh:
        json.dump(res, fh, indent=1, allow_nan=True)
    print(f"written {md} ({len(res['accuracy'])} methods, {len(res['sequences'])} test sequences)")
    if res["missing"]:
        print(f"runs without test predictions: {', '.join(res['missing'])}")
    return 0
