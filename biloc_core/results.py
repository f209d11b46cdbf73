"""RESULTS.md of the comparison, rebuilt from the stored per-frame predictions only (no model is loaded).

Inputs under the experiment directory (:mod:`biloc_core.experiment`): ``plan.json`` (which run is which method,
seed and group) and ``eval/test/<run>/predictions/<seq>.npz`` (:class:`biloc_core.evaluate.Predictions`). Every
number is recomputed from the predictions: per sequence the mean position error (m) and mean orientation error
(deg) of the K = 1 answer; the average over sequences; over seeds the mean and the sample standard deviation
(ddof = 1) of those numbers. The baselines (mean training pose, Scan Context retrieval) come from the predictions'
stored baseline poses. The cost table (Table 1 protocol) is passed in (:func:`cost_rows` measures it with
:mod:`biloc_core.complexity`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from biloc_core.complexity import TABLE1, measure_preset
from biloc_core.config import AuxSection
from biloc_core.errors import ExperimentError
from biloc_core.evaluate import Predictions
from biloc_core.geometry import pose_errors

METHOD_LABELS: dict[str, str] = {
    "teacher": "DiffLoc (real-valued)",
    "bhvit_fp": "BHViT full precision (real-valued)",
    "reactnet": "ReActNet",
    "binaryvit": "BinaryViT",
    "bhvit": "BHViT",
    "biloc": "BiLoc (BHViT + aux)",
}
METHOD_PRESETS: dict[str, str] = {
    "teacher": "diffloc-t",
    "bhvit_fp": "bhvit-fp-t",
    "reactnet": "reactnet-t",
    "binaryvit": "binaryvit-t",
    "bhvit": "bhvit-t",
    "biloc": "biloc-t",
}

#: Methods trained in the teacher stage (``train.stage=teacher``).
TEACHER_METHODS = ("teacher", "bhvit_fp")

#: How augmented labels differ from DiffLoc's, where a run augments (``augmentation_deviation``).
_LABELS = (
    "augmentation labels (`augment.label_mode: consistent`: label R_gt R_aug^T with the translation moved) "
    "instead of DiffLoc's R_aug R_gt with the translation unchanged"
)
CORRECTED_LABELS = f"Corrected {_LABELS}."

DEVIATIONS = (
    "No DINOv2 weights: DiffLoc-t's ViT (the run `teacher`) is trained from scratch, not initialised from DINOv2; "
    "as a stand-in place signal that run (only) trains with a pose-regression head (`train.pose_head_weight` 1).",
    "x0 prediction: every run's denoiser outputs the pose and is trained with DiffLoc's two L1 terms in pose space "
    "(`model.prediction: x0`), not DiffLoc's noise L1; DDIM derives the noise from it (docs/training.md).",
    "No static-object mask: sim-town has no semantic labels, so moving objects are not masked out of the range images.",
    "Lambda: the paper tuned lambda1 / lambda2 on a test sequence (Fig. 6); here they are fixed by the recipe "
    "(0.8 / 0.05) and the ablation is reported on the test drives only as an ablation, not used for selection.",
    "The pilot (validation drives) reuses the main teacher and the seed-0 BHViT run.",
)


@dataclass(frozen=True)
class SeqStats:
    """Mean errors of one run on one sequence: position (m) and orientation (deg), over n frames."""

    t_m: float
    r_deg: float
    n: int


def _frame_errors(pred: object, which: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-frame (position (N,) m, orientation (N,) deg) errors of ``which`` poses; None where not stored."""
    if which == "model":
        t_hat, q_hat = pred.t_pred, pred.q_pred
    else:
        if f"t_{which}" not in pred.extra:
            return None
        t_hat, q_hat = pred.extra[f"t_{which}"], pred.extra[f"q_{which}"]
    return pose_errors(t_hat, q_hat, pred.t_gt, pred.q_gt)


def sequence_stats(pred: object, which: str = "model") -> SeqStats | None:
    """Mean errors of the K = 1 answer (``which`` "model"), a stored baseline ("meanpose", "retrieval") or the
    feature-use control ("shuffled": the model decoding each window from another window's features)."""
    err = _frame_errors(pred, which)
    if err is None:
        return None
    te, re = err
    return SeqStats(float(np.mean(te)), float(np.mean(re)), int(te.size))


def passes_column(passes: int, frames: int) -> str:
    """Column name of the frames that ``passes`` training sequences passed (0: novel)."""
    what = "novel" if passes == 0 else f"{passes} pass" + ("es" if passes > 1 else "")
    return f"{what} ({frames} frames)"


def errors_by_passes(preds: dict[str, object], which: str = "model") -> dict[str, SeqStats] | None:
    """Mean errors over the frames of all sequences pooled by their passes (``Predictions.passes``: how many
    training sequences passed the frame's place, 0 = novel), keyed by :func:`passes_column` in order of passes.
    None when a sequence's predictions predate the field or lack the ``which`` poses."""
    te_all, re_all, passes = [], [], []
    for pred in preds.values():
        err = _frame_errors(pred, which)
        if err is None or pred.passes is None:
            return None
        te_all.append(err[0])
        re_all.append(err[1])
        passes.append(np.asarray(pred.passes))
    if not passes:
        return None
    te, re, n = np.concatenate(te_all), np.concatenate(re_all), np.concatenate(passes)
    out = {}
    for k in np.unique(n):
        sel = n == k
        out[passes_column(int(k), int(sel.sum()))] = SeqStats(
            float(te[sel].mean()), float(re[sel].mean()), int(sel.sum())
        )
    return out


def load_run(eval_dir: Path) -> dict[str, object]:
    """{sequence name: Predictions} of one evaluation directory (sorted by name)."""
    pdir = eval_dir / "predictions"
    files = sorted(pdir.glob("*.npz")) if pdir.is_dir() else []
    return {p.name: p for p in (Predictions.load_npz(f) for f in files)}


def spread(values: Sequence[float]) -> tuple[float, float | None]:
    """(mean, sample std with ddof = 1, or None for a single value)."""
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1)) if v.size > 1 else None)


def _fmt(mean: float, std: float | None, digits: int) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if std is not None else "")


def accuracy_table(runs: dict[str, list[dict[str, SeqStats]]], sequences: list[str], digits: int = 2) -> dict:
    """Per method, per sequence and average: mean over seeds (and std) of the mean errors.

    Args:
        runs: {method label: [per seed {sequence: SeqStats}]}. sequences: the column order.
    Returns {method: {sequence | "average": {t_m, t_std, r_deg, r_std, seeds}}}.
    """
    out: dict[str, dict] = {}
    for method, seeds in runs.items():
        row: dict[str, dict] = {}
        for seq in sequences:
            vals = [s[seq] for s in seeds if seq in s]
            if not vals:
                continue
            t, ts = spread([v.t_m for v in vals])
            r, rs = spread([v.r_deg for v in vals])
            row[seq] = {"t_m": t, "t_std": ts, "r_deg": r, "r_std": rs, "seeds": len(vals)}
        full = [s for s in seeds if all(q in s for q in sequences)]
        if full:
            t, ts = spread([float(np.mean([s[q].t_m for q in sequences])) for s in full])
            r, rs = spread([float(np.mean([s[q].r_deg for q in sequences])) for s in full])
            row["average"] = {"t_m": t, "t_std": ts, "r_deg": r, "r_std": rs, "seeds": len(full)}
        out[method] = row
    return out


def markdown_accuracy(tab: dict, sequences: list[str], digits: int = 2, average: bool = True) -> str:
    cols = [*sequences, "average"] if average else list(sequences)
    lines = ["| Method | seeds | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 2)]
    for method, row in tab.items():
        n = row.get("average", {}).get("seeds") or max((c["seeds"] for c in row.values()), default=0)
        cells = []
        for c in cols:
            s = row.get(c)
            cells.append(
                "-"
                if s is None
                else f"{_fmt(s['t_m'], s['t_std'], digits)} m / {_fmt(s['r_deg'], s['r_std'], digits)} deg"
            )
        lines.append(f"| {method} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def cost_rows(presets: Sequence[str]) -> dict[str, dict]:
    """Table 1 quantities of model presets (biloc_core.complexity, paper basis: 3 frames + 10 DDIM steps, K = 1)."""
    return {p: measure_preset(p).to_dict() for p in presets}


def markdown_costs(costs: dict[str, dict]) -> str:
    """Cost rows + the paper's Table 1 (params M, OPs G) of the paper-scale preset the CPU preset is scaled from."""
    lines = [
        "| Preset | Params (M) | OPs (G) | Memory (MB) | OPs per scan (G) | paper Table 1: Params (M) / OPs (G) |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in costs.items():
        paper = TABLE1.get(name.removesuffix("-t"))
        ref = f"{paper[0]:g} / {paper[1]:g}" if paper else "-"
        lines.append(
            f"| {name} | {c['params_m']:.3f} | {c['ops_g']:.4f} | {c['memory_mb']:.3f} | {c['scan_ops_g']:.4f} "
            f"| {ref} |"
        )
    lines += [
        "",
        "OPs = FLOPs + BOPs / 64 per window (3 frame encodings + 10 DDIM steps, K = 1); memory = 32 bits per real and "
        "1 bit per binary parameter. Rows are the registered presets (diffloc-t with its ConvStem; the sim-town "
        "teacher was trained with the patch stem, config/simtown.yaml).",
    ]
    return "\n".join(lines) + "\n"


def markdown_pilot(pilot: dict) -> str:
    """The pilot's checks (pilot.json) as a list, with PASSED / FAILED."""
    head = "Pilot on the validation drives: " + ("PASSED" if pilot["passed"] else "FAILED (the plan was forced on)")
    lines = [head, ""]
    for c in pilot["checks"]:
        verdict = "pass" if c["passed"] else "FAIL"
        lines.append(f"- {c['name']} ({c['rule']}): {c['lhs_m']:.2f} m vs {c['rhs_m']:.2f} m: {verdict}")
    split = pilot.get("split_m") or {}
    if split:
        lines += [
            "",
            "The same mean position errors on the seen and the novel validation frames (information only):",
            "",
        ]
        lines += ["| frames | n | teacher | Scan Context | BHViT |", "|---|---|---|---|---|"]
        for part, v in split.items():
            lines.append(
                f"| {part} | {v['n']} | {v['teacher']:.2f} m | {v['scan_context']:.2f} m | {v['bhvit']:.2f} m |"
            )
    window = pilot.get("novel_share_window")
    if window:

        def span(v: list[float] | None) -> str:
            return "no share" if v is None else f"{v[0]:.2f}-{v[1]:.2f}"

        lines += [
            "",
            "Shares of novel frames for which a drive with these seen / novel errors would pass (information only): "
            f"teacher beats retrieval {span(window['teacher_beats_retrieval'])}, binarization costs "
            f"{span(window['binarization_costs'])}, both {span(window['both'])}.",
        ]
    return "\n".join(lines) + "\n"


def _load_plan(exp_dir: Path) -> dict:
    """The stored plan (``plan.json``: {"preset", "steps"}); ExperimentError when there is none."""
    path = exp_dir / "plan.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ExperimentError(f"no experiment plan at {path} (run `biloc experiment paper` first): {err}") from err


def _plan_runs(plan: dict) -> list[dict]:
    """The test evaluation steps of a stored plan, each with its training run's overrides."""
    train = {s["run"]: s for s in plan["steps"] if s["kind"] == "train"}
    tests = [s for s in plan["steps"] if s["kind"] == "evaluate" and s["split"] == "test"]
    return [{**s, "overrides": train[s["run"]]["overrides"] if s["run"] in train else []} for s in tests]


def build_results(
    exp_dir: str | os.PathLike,
    md_path: str | os.PathLike,
    commit: str | None,
    costs: dict[str, dict] | None = None,
    digits: int = 2,
) -> dict:
    """Write the results markdown to ``md_path`` from the stored test predictions; return the numbers.

    Args:
        exp_dir: the experiment directory. commit: the git commit stamped in the header (None: "unknown").
        costs: {preset: CostReport.to_dict()} for the cost table (None: left out, stated in the file).
    Returns {"accuracy": accuracy_table(...), "baselines": ..., "ablation": [rows], "sequences": [...],
    "missing": [runs without predictions]}.
    """
    exp = Path(exp_dir)
    md = Path(md_path)
    plan = _load_plan(exp)
    runs = _plan_runs(plan)
    md.parent.mkdir(parents=True, exist_ok=True)  # the markdown and its plots
    by_method: dict[str, list[dict[str, SeqStats]]] = {}
    ablation: list[tuple[str, float, float, dict[str, SeqStats]]] = []
    baselines: dict[str, list[dict[str, SeqStats]]] = {}
    controls: dict[str, list[dict[str, SeqStats]]] = {}
    by_passes: dict[str, list[dict[str, SeqStats]]] = {}
    base_passes: dict[str, dict[str, SeqStats]] = {}
    plots: list[tuple[str, str, Path]] = []
    missing: list[str] = []
    sequences: set[str] = set()
    for s in runs:
        preds = load_run(exp / "eval" / "test" / s["run"])
        if not preds:
            if not s["optional"]:  # an ablation run not (yet) done is simply absent from the ablation table
                missing.append(s["run"])
            continue
        stats = {n: sequence_stats(p) for n, p in preds.items()}
        sequences.update(stats)
        if s["group"] == "ablation":
            l1, l2 = _lambdas(exp, s["run"], s["overrides"])
            ablation.append((s["run"], l1, l2, stats))
        else:
            label = METHOD_LABELS.get(s["method"], s["method"])
            by_method.setdefault(label, []).append(stats)
            shuffled = {n: sequence_stats(p, "shuffled") for n, p in preds.items()}
            if all(v is not None for v in shuffled.values()):
                controls.setdefault(f"{label}, shuffled features", []).append(shuffled)
            passed = errors_by_passes(preds)
            if passed is not None:
                by_passes.setdefault(label, []).append(passed)
        if s["run"] == "teacher" or not baselines:  # the teacher's (any run's until the teacher's is found)
            for which, label in (("meanpose", "mean training pose"), ("retrieval", "Scan Context retrieval")):
                b = {n: sequence_stats(p, which) for n, p in preds.items()}
                if all(v is not None for v in b.values()):
                    baselines[label] = [b]
                    passed = errors_by_passes(preds, which)
                    if passed is not None:
                        base_passes[label] = passed
        for n in preds:
            png = exp / "eval" / "test" / s["run"] / "plots" / f"trajectory_{n}.png"
            if png.exists():
                plots.append((s["run"], n, png))
    seqs = sorted(sequences)
    acc = accuracy_table(by_method, seqs, digits)
    base = accuracy_table(baselines, seqs, digits)
    ctrl = accuracy_table(controls, seqs, digits)
    if by_passes:  # the baselines' rows only beside the models'
        by_passes.update({label: [b] for label, b in base_passes.items()})
    pass_cols = list(dict.fromkeys(c for seeds in by_passes.values() for b in seeds for c in b))
    passes_tab = {  # no average column: the bins are not sequences
        m: {c: v for c, v in row.items() if c != "average"}
        for m, row in accuracy_table(by_passes, pass_cols, digits).items()
    }
    if ablation:
        centre = load_run(exp / "eval" / "test" / "biloc_s0")
        if centre:
            l1, l2 = _lambdas(exp, "biloc_s0", [])
            ablation.append(("biloc_s0", l1, l2, {n: sequence_stats(p) for n, p in centre.items()}))
    abl_rows = [
        {
            "run": run,
            "lambda1": l1,
            "lambda2": l2,
            "t_m": float(np.mean([st[q].t_m for q in seqs if q in st])),
            "r_deg": float(np.mean([st[q].r_deg for q in seqs if q in st])),
        }
        for run, l1, l2, st in sorted(ablation, key=lambda a: (a[1], a[2]))
    ]

    text = [
        "# BiLoc comparison on sim-town",
        "",
        f"Generated by `biloc experiment results` from the stored per-frame predictions of `{exp}` at git commit "
        f"`{commit or 'unknown'}`. Cells: mean position error (m) / mean orientation error (deg) of the K = 1 answer "
        "on the test drives; over seeds: mean ± sample standard deviation (ddof 1) of the per-seed numbers.",
        "",
        "## Pilot",
        "",
        markdown_pilot(json.loads((exp / "pilot.json").read_text()))
        if (exp / "pilot.json").exists()
        else "No pilot result (pilot.json) yet.\n",
        "## Accuracy (Table 2 style)",
        "",
        markdown_accuracy(acc, seqs, digits) if acc else "No test predictions yet.\n",
        "## Baselines (over the training drives)",
        "",
        markdown_accuracy(base, seqs, digits) if base else "No baseline poses stored in the predictions.\n",
        "## Feature-use control",
        "",
        "Each model again, every test window decoded from ANOTHER window's features (a fixed derangement, "
        "`biloc_core.evaluate.shuffled_windows`). A model that localises from the scan is much worse here than in "
        "the accuracy table; one that is not has only learned the pose prior.",
        "",
        markdown_accuracy(ctrl, seqs, digits) if ctrl else "No control poses stored in the predictions.\n",
        "## By training passes",
        "",
        "The test frames of all drives pooled by how many training sequences passed each frame's place (a training "
        "pose within the seen radius and heading of `biloc evaluate`; novel: none). Cells: mean errors over those "
        "frames; over seeds: mean ± sample standard deviation. The baselines are those of the table above.",
        "",
        markdown_accuracy(passes_tab, pass_cols, digits, average=False)
        if passes_tab
        else "The predictions do not store passes (evaluated before `biloc evaluate` recorded them).\n",
        "## Cost (Table 1 protocol, biloc_core.complexity)",
        "",
        markdown_costs(costs) if costs else "Not measured (`biloc experiment results --no-costs`).\n",
    ]
    if abl_rows:
        base_t = acc.get(METHOD_LABELS["bhvit"], {}).get("average", {}).get("t_m")
        png = md.parent / f"{md.stem}_ablation.png"
        plot_ablation(abl_rows, png, base_t)
        text += [
            "## Ablation: lambda1 / lambda2 (seed 0, average over the test drives)",
            "",
            "| run | lambda1 | lambda2 | position (m) | orientation (deg) |",
            "|---|---|---|---|---|",
            *[
                f"| {a['run']} | {a['lambda1']:g} | {a['lambda2']:g} | {a['t_m']:.{digits}f} "
                f"| {a['r_deg']:.{digits}f} |"
                for a in abl_rows
            ],
            "",
            f"![ablation]({png.name})",
            "",
        ]
    curves = validation_curves(exp, [r["run"] for r in runs])
    if curves:
        png = md.parent / f"{md.stem}_validation_curves.png"
        plot_curves(curves, png)
        text += ["## Validation curves", "", markdown_curves(curves, png.name, digits)]
    if plots:
        text += ["## Trajectory plots", ""]
        text += [f"- {run} / {seq}: [{png.name}]({os.path.relpath(png, md.parent)})" for run, seq, png in plots]
        text.append("")
    if missing:
        text += ["## Missing", "", "Runs without test predictions yet: " + ", ".join(missing) + ".", ""]
    deviations = [
        scale_deviation(exp, plan.get("preset"), runs),
        teacher_deviation(plan),
        augmentation_deviation(exp, runs),
        *DEVIATIONS,
    ]
    text += ["## Deviations from the paper", "", *[f"- {d}" for d in deviations], ""]
    md.write_text("\n".join(text))
    return {
        "accuracy": acc,
        "baselines": base,
        "controls": ctrl,
        "by_passes": passes_tab,
        "ablation": abl_rows,
        "sequences": seqs,
        "missing": missing,
        "validation_curves": {run: [list(p) for p in pts] for run, pts in curves.items()},
    }


def validation_curves(exp_dir: str | os.PathLike, runs: Sequence[str]) -> dict[str, list[tuple[int, float]]]:
    """Per run with a ``runs/<run>/metrics.jsonl``: its (epoch, validation mean position error m) of every epoch
    record that has one, in epoch order (a resumed run repeats an epoch: its last record counts)."""
    out: dict[str, list[tuple[int, float]]] = {}
    for run in runs:
        path = Path(exp_dir) / "runs" / run / "metrics.jsonl"
        if not path.exists():
            continue
        by_epoch: dict[int, float] = {}
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError as err:
                raise ExperimentError(f"{path}: a line is not JSON: {err}") from err
            if rec.get("kind") == "epoch" and rec.get("val_mean_t_m") is not None:
                by_epoch[int(rec["epoch"])] = float(rec["val_mean_t_m"])
        if by_epoch:
            out[run] = sorted(by_epoch.items())
    return out


def markdown_curves(curves: dict[str, list[tuple[int, float]]], png: str | None, digits: int = 2) -> str:
    """Table of the validation curves (epochs, best epoch and error, last error) and a link to their plot."""
    lines = [
        "Validation mean position error (m) per epoch, from each run's `runs/<run>/metrics.jsonl` (the validation "
        "drives, never the test drives; the best epoch's checkpoint is the one evaluated).",
        "",
        "| run | epochs | best (epoch) | last |",
        "|---|---|---|---|",
    ]
    for run, pts in curves.items():
        best = min(pts, key=lambda p: p[1])
        lines.append(f"| {run} | {len(pts)} | {best[1]:.{digits}f} ({best[0]}) | {pts[-1][1]:.{digits}f} |")
    if png:
        lines += ["", f"![validation curves]({png})"]
    return "\n".join(lines) + "\n"


def plot_curves(curves: dict[str, list[tuple[int, float]]], png: str | os.PathLike) -> None:
    """The validation curves as one figure (matplotlib, Agg): error (m) against epoch, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for run, pts in curves.items():
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", label=run)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation mean position error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def plot_ablation(rows: Sequence[dict], png: str | os.PathLike, baseline_t_m: float | None = None) -> None:
    """Fig. 6 of the paper: mean position error (m) against lambda1 (runs at the recipe's lambda2) and against
    lambda2 (runs at the recipe's lambda1), one panel each; ``baseline_t_m`` (plain BHViT, lambda1 = lambda2 = 0,
    over its seeds) as a dashed line. ``rows``: the ablation rows of :func:`build_results`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.5), sharey=True)
    for ax, (swept, fixed, fixed_value) in zip(
        axes, (("lambda1", "lambda2", AuxSection.lambda2), ("lambda2", "lambda1", AuxSection.lambda1)), strict=True
    ):
        pts = sorted((r[swept], r["t_m"]) for r in rows if math.isclose(r[fixed], fixed_value))
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", color="tab:red", label="BiLoc, seed 0")
        if baseline_t_m is not None:
            ax.axhline(baseline_t_m, color="k", ls="--", lw=1, label="BHViT (lambda1 = lambda2 = 0), mean over seeds")
        ax.set_xlabel(f"{swept} ({fixed} = {fixed_value:g})")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean position error (m), test average")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def _run_values(exp: Path, run: str, overrides: Sequence[str], defaults: dict[str, object]) -> dict[str, object]:
    """Recipe values of a run, by dotted name: its stored config.yaml, else its plan overrides, else ``defaults``
    (a default of None: not known)."""
    import yaml

    cfg = exp / "runs" / run / "config.yaml"
    if cfg.exists():
        stored = yaml.safe_load(cfg.read_text()) or {}
        out = {}
        for name, default in defaults.items():
            section, key = name.split(".", 1)
            out[name] = (stored.get(section) or {}).get(key, default)
        return out
    out = dict(defaults)
    for o in overrides:
        name, _, value = o.partition("=")
        if name in out:
            out[name] = yaml.safe_load(value)
    return out


def _lambdas(exp: Path, run: str, overrides: Sequence[str]) -> tuple[float, float]:
    """aux.lambda1 / aux.lambda2 of a run (``_run_values``; schema defaults where neither source has them)."""

    v = _run_values(exp, run, overrides, {"aux.lambda1": AuxSection.lambda1, "aux.lambda2": AuxSection.lambda2})
    return float(v["aux.lambda1"]), float(v["aux.lambda2"])


def distilled_teacher(plan: dict) -> str | None:
    """The run the pilot measured against and BiLoc distils from: the pilot step's dependency on a validation
    evaluation other than ``bhvit_s0`` (None for a plan without a pilot)."""
    for step in plan.get("steps", []):
        if step["kind"] == "pilot":
            for dep in step["depends"]:
                run = dep.removeprefix("eval/validation/")
                if run != dep and run != "bhvit_s0":
                    return run
    return None


def teacher_deviation(plan: dict) -> str:
    """Which teacher BiLoc distils from (the paper: DiffLoc with DINOv2) and, where it is not DiffLoc, why."""
    run = distilled_teacher(plan)
    if run in (None, "teacher"):
        return "Teacher: BiLoc distils from the real-valued DiffLoc-t run (`teacher`), as the paper from DiffLoc."
    return (
        f"Teacher: BiLoc distils from `{run}`, BHViT's full-precision twin (preset `bhvit-fp-t`: the student's "
        "network with every binary site real), not from DiffLoc, and the pilot measures the binarization cost against "
        "it. The from-scratch DiffLoc-t (`teacher`, kept as a baseline row) localised the places the training drives "
        "passed worse than the binary BHViT student (docs/training.md, the full-precision twin)."
    )


def augmentation_deviation(exp: Path, runs: Sequence[dict]) -> str:
    """Whether the runs augmented, from their ``augment.enabled`` (``_run_values``; runs where it is unknown are
    left out): DiffLoc trains with random rotations and translations, so runs without them deviate."""
    on, off = [], []
    for s in runs:
        v = _run_values(exp, s["run"], s["overrides"], {"augment.enabled": None})["augment.enabled"]
        if v is not None:
            (on if v else off).append(s["run"])
    if off and not on:
        return (
            "No augmentation: every run trained with `augment.enabled` false, without DiffLoc's random rotations and "
            f"translations of the cloud (where it is enabled, corrected {_LABELS})."
        )
    if on and off:
        return f"Corrected {_LABELS}; augmented runs: {', '.join(on)}; the others trained without augmentation."
    return CORRECTED_LABELS


def scale_deviation(exp: Path, preset: str | None, runs: Sequence[dict]) -> str:
    """The CPU-scale deviation, with the batch and epochs the runs of this plan were trained with.

    ``runs``: the plan's test steps with their training overrides (``_plan_runs``). The values come from each run's
    stored config.yaml (else its overrides; a run with neither is left out), so the sentence says what was run.
    """
    seen: dict[str, set[tuple[int, int]]] = {"teacher": set(), "students": set()}
    for s in runs:
        v = _run_values(exp, s["run"], s["overrides"], {"train.batch_size": None, "train.epochs": None})
        if s["group"] == "ablation" or None in v.values():  # a run neither trained here nor given both values
            continue
        seen["teacher" if s["method"] in TEACHER_METHODS else "students"].add(
            (int(v["train.batch_size"]), int(v["train.epochs"]))
        )
    parts = []
    for who, vals in seen.items():
        if vals:
            parts.append(f"{who}: " + ", ".join(f"batch {b}, {e} epochs" for b, e in sorted(vals)))
    where = f"sim-town `{preset}`" if preset else "sim-town"
    trained = f" ({'; '.join(parts)}; the paper: batch 50, 200 epochs)" if parts else ""
    return (
        f"CPU scale: the `-t` model presets (widths x 1/8, depths x 1/2), {where} instead of Oxford / NCLT"
        f"{trained}, config/simtown.yaml; DiffLoc-t uses the patch stem instead of the ConvStem."
    )
