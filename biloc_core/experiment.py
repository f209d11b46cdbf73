"""The BiLoc comparison on sim-town as an explicit, resumable plan (``biloc experiment paper``).

Layout under the experiment directory ``DIR``:

- ``data/``: sim-town drives + ``splits.yaml``, generated deterministically (world seed 0, drive seed 0, the
  validation drives from drive seed 1) when missing; never committed. ``cache/``: the frame cache shared by all runs
  (and the teacher's offline features beside it).
- ``runs/<run>/``: one ``biloc train`` results folder per training run; ``finished.json`` marks a finished run.
- ``eval/validation/<run>/`` (pilot) and ``eval/test/<run>/``: ``biloc evaluate`` outputs (``table.json``,
  ``results.json``, ``predictions/<seq>.npz``, ``plots/``) with the training drives as ``--train-bags`` (seen / novel
  split, mean-pose and Scan Context baselines); ``done.json`` marks a finished evaluation.
- ``pilot.json``: the pilot checks (teacher beats retrieval, retrieval beats the mean pose, BHViT's error >= 1.3x
  the teacher's, all on the validation drives). ``plan.json``: the plan as last executed (read by
  :mod:`biloc_core.results`).

The pilot reuses the main teacher and the seed-0 BHViT student (same recipe; the pilot only adds an evaluation on
the validation drives), so the pilot costs two evaluations, not two extra trainings.

Steps are executed in plan order; a step whose marker exists is skipped, a training run with a checkpoint but no
marker resumes (``train(..., resume=True)``: the interrupted epoch is repeated from the last checkpoint).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from biloc_core.config import load_config
from biloc_core.errors import ConfigError, ExperimentError
from biloc_core.evaluate import evaluate_model
from biloc_core.sim.generate import generate
from biloc_core.sim.presets import get_sim_preset
from biloc_core.train import train

STEP_KINDS = ("data", "train", "evaluate", "pilot")
PILOT_RATIO = 1.3
PLAN_FILE = "plan.json"
PILOT_FILE = "pilot.json"
FINISHED = "finished.json"
EVAL_DONE = "done.json"


@dataclass(frozen=True)
class Profile:
    """How a sim-town preset is trained: epochs of the students and of the teacher, optional step cap per epoch.

    Attributes:
        sim_preset: ``biloc simulate`` preset name. student_epochs / teacher_epochs: ``train.epochs``.
        max_steps_per_epoch: ``train.max_steps_per_epoch`` (0 = all windows).
        overrides: further recipe overrides for every run (``NAME=VALUE``).
        fp_teacher: BiLoc distils from (and the pilot measures against) BHViT's full-precision twin, the run
            :data:`FP_TEACHER_RUN` (teacher stage with :data:`FP_TEACHER`), instead of the recipe's DiffLoc-t; the
            DiffLoc-t run ``teacher`` then stays in the comparison as a baseline (same recipe, not distilled from).
    """

    sim_preset: str
    student_epochs: int
    teacher_epochs: int
    max_steps_per_epoch: int = 0
    overrides: tuple[str, ...] = ()
    fp_teacher: bool = False


#: The teacher's additions to the recipe: the pose head stands in for the DINOv2 initialisation this machine cannot
#: download (docs/training.md: on the repeated sim-town drives it was worth 13 m at equal epochs and kept the token
#: std at 0.19 against 0.036). The students keep the paper's losses (pose_head_weight 0, the recipe's default).
TEACHER_OVERRIDES: tuple[str, ...] = ("train.pose_head_weight=1.0",)

#: The full-precision BHViT teacher's recipe additions (docs/training.md, the full-precision twin): the BHViT
#: students' own network with every binary site real, trained with their losses (no pose head: on standard's
#: validation drive the pose head made the twin worse, 35.9 against 33.3 m). The from-scratch DiffLoc-t teacher
#: localised the places the training drives passed worse than the binary BHViT student, so it could not show what
#: binarization costs.
FP_TEACHER: tuple[str, ...] = ("model.preset=bhvit-fp-t", "model.overrides={}")

#: The run that trains the full-precision teacher (profiles with ``fp_teacher``).
FP_TEACHER_RUN = "bhvit_fp"

#: Method of each teacher run (the students' runs are named after their method and seed).
RUN_METHODS: dict[str, str] = {"teacher": "teacher", FP_TEACHER_RUN: "bhvit_fp"}

#: Budget per preset (docs/training.md, "Running the comparison"). standard: 16 epochs of ~106 steps of 8 for every
#: run (~1,700 steps, as small's 30): bhvit-t ~15 min, the patch-stem teacher ~47 min, reactnet-t ~1 h on one thread.
PROFILES: dict[str, Profile] = {
    "tiny": Profile("tiny", student_epochs=2, teacher_epochs=2, max_steps_per_epoch=4),
    "small": Profile("small", student_epochs=30, teacher_epochs=30, overrides=("train.batch_size=8",)),
    "standard": Profile(
        "standard",
        student_epochs=16,
        teacher_epochs=16,
        overrides=("train.batch_size=8",),
        fp_teacher=True,
    ),
}

#: Student method -> CPU model preset.
STUDENTS: dict[str, str] = {
    "reactnet": "reactnet-t",
    "binaryvit": "binaryvit-t",
    "bhvit": "bhvit-t",
    "biloc": "biloc-t",
}

#: The reduced lambda1 / lambda2 ablation (Fig. 6): one axis at a time around the recipe's (0.8, 0.05).
ABLATION_GRID: tuple[tuple[float, float], ...] = ((0.4, 0.05), (1.6, 0.05), (0.8, 0.0), (0.8, 0.2))


#: Training throughput (windows/s, fp32, one thread, loaded 2-core machine; docs/BENCHMARKS.md "Training throughput
#: per preset") used for the plan's time estimates. The teacher entry is diffloc-t with the patch stem; reactnet and
#: biloc as re-measured after the one-pass attention quantizers (load ~3.5; the others at load 3-7 before).
WINDOWS_PER_S: dict[str, float] = {
    "teacher": 3.37,
    "bhvit_fp": 14.8,
    "reactnet": 1.95,
    "binaryvit": 14.7,
    "bhvit": 14.8,
    "biloc": 8.7,
}

#: Nominal training frames (= windows per epoch) per sim-town preset when no data is there yet to count.
NOMINAL_TRAIN_FRAMES: dict[str, int] = {"tiny": 34, "small": 500, "standard": 850}


@dataclass(frozen=True)
class Step:
    """One step of the plan.

    Attributes:
        name: unique step name (``data``, ``train/<run>``, ``eval/<split>/<run>``, ``pilot``).
        kind: one of :data:`STEP_KINDS`. run: the training run it belongs to (train / evaluate steps).
        method: teacher, reactnet, binaryvit, bhvit, biloc (train / evaluate steps). seed: ``train.seed``.
        split: "validation" or "test" (evaluate steps). overrides: recipe overrides of a training run.
        depends: names of the steps that must be done first. optional: left out unless asked for (ablation).
        group: "pilot", "main" or "ablation".
    """

    name: str
    kind: str
    run: str | None = None
    method: str | None = None
    seed: int = 0
    split: str | None = None
    overrides: tuple[str, ...] = ()
    depends: tuple[str, ...] = ()
    optional: bool = False
    group: str = "main"


@dataclass
class Plan:
    """The whole comparison: ordered steps (every step after its dependencies) and where they write."""

    out: Path
    preset: str
    steps: list[Step] = field(default_factory=list)

    def step(self, name: str) -> Step:
        for s in self.steps:
            if s.name == name:
                return s
        raise ExperimentError(f"no step {name!r} in the plan; steps: {[s.name for s in self.steps]}")

    @property
    def data_dir(self) -> Path:
        return self.out / "data"

    @property
    def cache_dir(self) -> Path:
        return self.out / "cache"

    def run_dir(self, run: str) -> Path:
        return self.out / "runs" / run

    def eval_dir(self, split: str, run: str) -> Path:
        return self.out / "eval" / split / run

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset, "steps": [asdict(s) for s in self.steps]}


def _run_steps(
    run: str,
    method: str,
    seed: int,
    overrides: list[str],
    depends: list[str],
    group: str,
    optional: bool = False,
) -> tuple[Step, Step]:
    """(training step, test evaluation step) of one run; the test evaluation waits for the pilot."""
    train = Step(
        f"train/{run}", "train", run=run, method=method, seed=seed, overrides=tuple(overrides),
        depends=tuple(depends), optional=optional, group=group,
    )  # fmt: skip
    test = Step(
        f"eval/test/{run}", "evaluate", run=run, method=method, seed=seed, split="test",
        depends=(train.name, "pilot"), optional=optional, group=group,
    )  # fmt: skip
    return train, test


def _validation_step(train: Step) -> Step:
    return Step(
        f"eval/validation/{train.run}", "evaluate", run=train.run, method=train.method, seed=train.seed,
        split="validation", depends=(train.name,), group="pilot",
    )  # fmt: skip


def check_order(steps: Sequence[Step]) -> None:
    """Raise ExperimentError unless names are unique and every dependency comes earlier in the list."""
    seen: set[str] = set()
    for s in steps:
        if s.kind not in STEP_KINDS:
            raise ExperimentError(f"step {s.name}: unknown kind {s.kind!r}; expected one of {STEP_KINDS}")
        if s.name in seen:
            raise ExperimentError(f"step name {s.name!r} appears twice in the plan")
        late = [d for d in s.depends if d not in seen]
        if late:
            raise ExperimentError(f"step {s.name} depends on {late}, which do not come before it in the plan")
        seen.add(s.name)


def build_plan(
    out: str | os.PathLike, preset: str = "standard", seeds: int = 3, ablation: bool = True, extra: Sequence[str] = ()
) -> Plan:
    """The comparison's steps for a sim-town preset.

    Args:
        out: experiment directory. preset: a :data:`PROFILES` key. seeds: seeds of the BHViT / BiLoc pair (>= 1).
        ablation: include the lambda ablation runs (optional steps: executed only when asked for).
        extra: overrides applied to every training run after the profile's (e.g. a smaller model for tests).
    """
    if preset not in PROFILES:
        raise ConfigError(f"unknown experiment preset {preset!r}; known: {sorted(PROFILES)}")
    if seeds < 1:
        raise ConfigError(f"seeds must be >= 1; found {seeds}")
    prof = PROFILES[preset]
    common = [f"train.max_steps_per_epoch={prof.max_steps_per_epoch}", *prof.overrides]
    teacher_stage = [*common, "train.stage=teacher", f"train.epochs={prof.teacher_epochs}"]
    teacher_o = [*teacher_stage, *TEACHER_OVERRIDES, *extra]
    distill = distillation_teacher(preset)
    teacher_dir = Path(out).absolute() / "runs" / distill

    def student(method: str, seed: int, more: Sequence[str] = ()) -> list[str]:
        o = [*common, "train.stage=student", f"model.preset={STUDENTS[method]}", "model.overrides={}"]
        o += [f"train.epochs={prof.student_epochs}", f"train.seed={seed}", *more]
        if method == "biloc":
            o += ["aux.enabled=true", f"train.teacher={teacher_dir}"]
        return o + list(extra)

    steps = [Step("data", "data", group="pilot")]
    pilot_tests = []
    distill_o = [*teacher_stage, *FP_TEACHER, *extra] if prof.fp_teacher else teacher_o
    for run, method, o in ((distill, RUN_METHODS[distill], distill_o), ("bhvit_s0", "bhvit", student("bhvit", 0))):
        tr, te = _run_steps(run, method, 0, o, ["data"], "pilot")
        steps += [tr, _validation_step(tr)]
        pilot_tests.append(te)
    steps.append(
        Step("pilot", "pilot", depends=(f"eval/validation/{distill}", "eval/validation/bhvit_s0"), group="pilot")
    )
    steps += pilot_tests
    after = ["pilot"]
    if distill != "teacher":  # real DiffLoc stays in the comparison as a baseline
        steps += _run_steps("teacher", "teacher", 0, teacher_o, after, "main")
    for method in ("reactnet", "binaryvit"):
        steps += _run_steps(method, method, 0, student(method, 0), after, "main")
    for seed in range(seeds):
        if seed > 0:
            steps += _run_steps(f"bhvit_s{seed}", "bhvit", seed, student("bhvit", seed), after, "main")
        steps += _run_steps(
            f"biloc_s{seed}", "biloc", seed, student("biloc", seed), after + [f"train/{distill}"], "main"
        )
    if ablation:
        for l1, l2 in ABLATION_GRID:
            name = f"biloc_l1_{l1:g}_l2_{l2:g}"
            o = student("biloc", 0, [f"aux.lambda1={l1}", f"aux.lambda2={l2}"])
            steps += _run_steps(name, "biloc", 0, o, after + [f"train/{distill}"], "ablation", optional=True)
    check_order(steps)
    return Plan(Path(out), preset, steps)


def distillation_teacher(preset: str) -> str:
    """The run of ``preset``'s plan that BiLoc distils from and the pilot measures against."""
    return FP_TEACHER_RUN if PROFILES[preset].fp_teacher else "teacher"


def select(plan: Plan, only: Sequence[str] | None = None, include_optional: bool = False) -> list[Step]:
    """The steps to execute, in plan order: all non-optional steps (plus optional ones when asked), or only the
    steps of the named runs / steps and everything they depend on (transitively)."""
    if not only:
        return [s for s in plan.steps if include_optional or not s.optional]
    names = {s.name for s in plan.steps}
    wanted: set[str] = set()
    for item in only:
        hits = [s.name for s in plan.steps if s.name == item or s.run == item]
        if not hits:
            runs = sorted({s.run for s in plan.steps if s.run})
            raise ExperimentError(f"--only {item!r}: no such run or step; runs: {runs}; steps also: data, pilot")
        wanted.update(hits)
    todo = list(wanted)
    while todo:
        s = plan.step(todo.pop())
        for d in s.depends:
            if d in names and d not in wanted:
                wanted.add(d)
                todo.append(d)
    return [s for s in plan.steps if s.name in wanted]


# --- status -------------------------------------------------------------------------------------------------------


def step_status(plan: Plan, step: Step) -> str:
    """Status of a step: done, partial or pending.

    "partial": a training run with a checkpoint but no finished marker (it resumes), or a data directory without
    splits.yaml (it is regenerated).
    """
    if step.kind == "data":
        if (plan.data_dir / "splits.yaml").exists():
            return "done"
        return "partial" if plan.data_dir.exists() else "pending"
    if step.kind == "train":
        rd = plan.run_dir(step.run or "")
        if (rd / FINISHED).exists():
            return "done"
        return "partial" if (rd / "checkpoint.safetensors").exists() else "pending"
    if step.kind == "evaluate":
        return "done" if (plan.eval_dir(step.split or "", step.run or "") / EVAL_DONE).exists() else "pending"
    if step.kind == "pilot":
        return "done" if (plan.out / PILOT_FILE).exists() else "pending"
    raise ExperimentError(f"unknown step kind {step.kind!r}")


def train_frames(plan: Plan) -> tuple[int, bool]:
    """(training frames, counted) from ``splits.yaml`` when the data exists, else the preset's nominal figure."""
    path = plan.data_dir / "splits.yaml"
    if path.exists():
        doc = yaml.safe_load(path.read_text()) or {}
        drives = doc.get("drives", {})
        if all(n in drives for n in doc.get("train", [])):
            return int(sum(drives[n]["scans"] for n in doc["train"])), True
    return NOMINAL_TRAIN_FRAMES[plan.preset], False


def estimate_minutes(plan: Plan, step: Step, frames: int, batch_size: int = 16) -> float | None:
    """Estimated training minutes of a train step (epochs x windows / measured windows/s; validation excluded)."""
    if step.kind != "train" or step.method not in WINDOWS_PER_S:
        return None
    o = dict(x.split("=", 1) for x in step.overrides)
    windows = frames
    cap = int(o.get("train.max_steps_per_epoch", 0))
    if cap:
        windows = min(windows, cap * batch_size)
    return int(o["train.epochs"]) * windows / WINDOWS_PER_S[step.method] / 60.0


# --- pilot checks -------------------------------------------------------------------------------------------------


def pilot_checks(teacher_rows: dict[str, dict], bhvit_rows: dict[str, dict], ratio: float = PILOT_RATIO) -> dict:
    """The pilot's three checks on average mean position errors (m) of the validation drives.

    Args:
        teacher_rows: the teacher's ``results.json`` rows (``model (K=1)``, ``mean training pose``, ``Scan Context
            retrieval``, each ``{sequences, average}``). bhvit_rows: the BHViT student's rows (``model (K=1)``).
    Returns ``{passed, checks: [{name, passed, lhs_m, rhs_m, rule}], errors_m: {...}}``.
    """

    def avg(rows: dict[str, dict], row: str, who: str) -> float:
        if row not in rows:
            raise ExperimentError(f"pilot: the {who} evaluation has no row {row!r}; found {sorted(rows)}")
        return float(rows[row]["average"]["mean_t_m"])

    teacher = avg(teacher_rows, "model (K=1)", "teacher")
    retrieval = avg(teacher_rows, "Scan Context retrieval", "teacher")
    meanpose = avg(teacher_rows, "mean training pose", "teacher")
    bhvit = avg(bhvit_rows, "model (K=1)", "BHViT")
    checks = [
        ("teacher beats retrieval", teacher < retrieval, teacher, retrieval, "teacher < Scan Context"),
        ("retrieval beats mean pose", retrieval < meanpose, retrieval, meanpose, "Scan Context < mean pose"),
        ("binarization costs", bhvit >= ratio * teacher, bhvit, ratio * teacher, f"BHViT >= {ratio:g} x teacher"),
    ]
    out = [
        {"name": n, "passed": bool(p and not (math.isnan(a) or math.isnan(b))), "lhs_m": a, "rhs_m": b, "rule": r}
        for n, p, a, b, r in checks
    ]
    result = {
        "passed": all(c["passed"] for c in out),
        "checks": out,
        "errors_m": {"teacher": teacher, "scan_context": retrieval, "mean_pose": meanpose, "bhvit": bhvit},
    }
    # information only (the checks above decide): the same errors on the seen and on the novel validation frames,
    # where the evaluations have those rows; retrieval's errors are bimodal, so the two regimes can disagree
    split = {}
    for part in ("seen", "novel"):
        got = {
            "teacher": teacher_rows.get(f"model (K=1), {part}"),
            "scan_context": teacher_rows.get(f"Scan Context retrieval, {part}"),
            "bhvit": bhvit_rows.get(f"model (K=1), {part}"),
        }
        if all(v is not None for v in got.values()):
            split[part] = {k: float(v["average"]["mean_t_m"]) for k, v in got.items()}
            split[part]["n"] = int(got["teacher"]["average"]["n"])
    if split:
        result["split_m"] = split
        if "seen" in split and "novel" in split:
            result["novel_share_window"] = novel_share_window(split["seen"], split["novel"], ratio)
    return result


def _share_interval(seen_margin: float, novel_margin: float) -> tuple[float, float] | None:
    """Novel shares f in [0, 1] where (1 - f) * seen_margin + f * novel_margin > 0 (None: no f), as (lo, hi)."""
    if seen_margin > 0 and novel_margin > 0:
        return (0.0, 1.0)
    if seen_margin <= 0 and novel_margin <= 0:
        return None
    root = seen_margin / (seen_margin - novel_margin)  # where the line crosses 0, inside (0, 1)
    return (root, 1.0) if novel_margin > 0 else (0.0, root)


def novel_share_window(seen: dict, novel: dict, ratio: float = PILOT_RATIO) -> dict:
    """For which share of novel frames the two checks that set the teacher against retrieval and BHViT would pass.

    A drive's mean error is (1 - f) * seen + f * novel for its novel share f, so each check is linear in f. With the
    seen / novel mean errors (m) of ``split_m`` (teacher, scan_context, bhvit), this returns the intervals of f for
    "teacher beats retrieval", for "binarization costs" and for both; ``null`` where no f in [0, 1] passes. It
    reads how far the benchmark's seen / novel mix decides the pilot (docs/training.md): information only.
    Returns ``{teacher_beats_retrieval, binarization_costs, both}``, each ``[lo, hi]`` or None.
    """
    first = _share_interval(seen["scan_context"] - seen["teacher"], novel["scan_context"] - novel["teacher"])
    third = _share_interval(seen["bhvit"] - ratio * seen["teacher"], novel["bhvit"] - ratio * novel["teacher"])
    both = None
    if first is not None and third is not None and max(first[0], third[0]) < min(first[1], third[1]):
        both = (max(first[0], third[0]), min(first[1], third[1]))
    return {
        k: (None if v is None else [float(v[0]), float(v[1])])
        for k, v in (("teacher_beats_retrieval", first), ("binarization_costs", third), ("both", both))
    }


def pilot_failure_message(result: dict) -> str:
    """What failed in a pilot result (:func:`pilot_checks`) and what to do about it."""
    failed = [
        f"{c['name']} ({c['rule']}: {c['lhs_m']:.3f} m vs {c['rhs_m']:.3f} m)"
        for c in result["checks"]
        if not c["passed"]
    ]
    return (
        "pilot failed on the validation drives: " + "; ".join(failed) + ". Resize the benchmark (sim-town preset, "
        "model presets, epochs) until it can show what binarization costs, or pass --force to go on anyway"
    )


# --- execution ----------------------------------------------------------------------------------------------------


@dataclass
class Backend:
    """The library calls the executor makes (swapped in tests). Signatures as :func:`biloc_core.sim.generate.
    generate`, :func:`biloc_core.train.train` and :func:`biloc_core.evaluate.evaluate_model`."""

    simulate: Callable[..., Any]
    train: Callable[..., Any]
    evaluate: Callable[..., Any]
    plots: Callable[[Any, Path], None] | None = None


def default_backend() -> Backend:
    def simulate(preset: str, out: Path) -> None:
        generate(get_sim_preset(preset), out, world_seed=0, drive_seed=0)

    return Backend(simulate=simulate, train=train, evaluate=evaluate_model)


def read_splits(data_dir: Path) -> dict[str, list[str]]:
    """{train, validation, test: absolute bag paths} from ``data_dir/splits.yaml``."""
    path = data_dir / "splits.yaml"
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ExperimentError(f"no sim-town splits at {path}: {err}") from err
    out = {}
    for split in ("train", "validation", "test"):
        names = doc.get(split) or []
        if not names:
            raise ExperimentError(f"{path}: split {split!r} is empty; expected at least one drive")
        out[split] = [str((data_dir / n).absolute()) for n in names]
    return out


def run_config(plan: Plan, step: Step, recipe: str | os.PathLike) -> Any:
    """The recipe of a training step: ``recipe`` + the sim-town bags, shared cache, the step's overrides."""
    sp = read_splits(plan.data_dir)
    base = [
        f"name={step.run}",
        f"data.bags={json.dumps(sp['train'])}",
        f"data.val_bags={json.dumps(sp['validation'])}",
        f"data.cache_dir={plan.cache_dir.absolute()}",
    ]
    return load_config(recipe, base + list(step.overrides))


def execute(
    plan: Plan,
    steps: Sequence[Step],
    recipe: str | os.PathLike,
    backend: Backend | None = None,
    force: bool = False,
    on_step: Callable[[Step, str], None] | None = None,
    train_kwargs: dict[str, Any] | None = None,
    eval_kwargs: dict[str, Any] | None = None,
) -> dict[str, str]:
    """Execute ``steps`` in order, skipping done ones and resuming partial training runs.

    Args:
        recipe: the base recipe (config/simtown.yaml); bags, cache and per-run overrides are set here.
        force: go on after a failed pilot (the failure stays in pilot.json).
        on_step(step, action): called before each step with "skip", "run" or "resume" (the CLI prints it).
        train_kwargs / eval_kwargs: extra keyword arguments of the backend's train / evaluate (progress callbacks).
    Returns {step name: what happened ("skipped", "ran", "resumed")}. Raises ExperimentError on a failed pilot.
    """
    be = backend or default_backend()
    plan.out.mkdir(parents=True, exist_ok=True)
    (plan.out / PLAN_FILE).write_text(json.dumps(plan.to_dict(), indent=1) + "\n")
    say = on_step or (lambda _s, _a: None)
    done: dict[str, str] = {}
    for step in steps:
        status = step_status(plan, step)
        if status == "done":
            if step.kind == "pilot":
                _gate(json.loads((plan.out / PILOT_FILE).read_text()), force)
            say(step, "skip")
            done[step.name] = "skipped"
            continue
        missing = [d for d in step.depends if step_status(plan, plan.step(d)) != "done"]
        if missing:
            raise ExperimentError(f"step {step.name}: dependencies not done: {missing}")
        say(step, "resume" if status == "partial" and step.kind == "train" else "run")
        if step.kind == "data":
            if plan.data_dir.exists():  # an interrupted generation: regenerated from scratch (deterministic)
                shutil.rmtree(plan.data_dir)
            be.simulate(PROFILES[plan.preset].sim_preset, plan.data_dir)
        elif step.kind == "train":
            cfg = run_config(plan, step, recipe)
            rd = plan.run_dir(step.run or "")
            res = be.train(cfg, rd, resume=status == "partial", **(train_kwargs or {}))
            if res.epochs_done < cfg.train.epochs:
                raise ExperimentError(f"{step.name}: stopped after {res.epochs_done} of {cfg.train.epochs} epochs")
            fin = {"epochs": res.epochs_done, "steps": res.global_step, "best_val_t_m": res.best_val_t_m}
            (rd / FINISHED).write_text(json.dumps(fin) + "\n")
        elif step.kind == "evaluate":
            _evaluate(plan, step, be, eval_kwargs or {})
        elif step.kind == "pilot":
            result = _pilot(plan)
            (plan.out / PILOT_FILE).write_text(json.dumps(result, indent=1, allow_nan=True) + "\n")
            _gate(result, force)
        done[step.name] = "resumed" if status == "partial" and step.kind == "train" else "ran"
    return done


def _gate(result: dict, force: bool) -> None:
    if not result["passed"] and not force:
        raise ExperimentError(pilot_failure_message(result))


def _evaluate(plan: Plan, step: Step, be: Backend, kwargs: dict[str, Any]) -> None:
    sp = read_splits(plan.data_dir)
    out = plan.eval_dir(step.split or "", step.run or "")
    rd = plan.run_dir(step.run or "")
    ev = be.evaluate(
        str(rd), sp[step.split or ""], out, train_bags=sp["train"], cache_dir=str(plan.cache_dir), **kwargs
    )
    if be.plots is not None:
        be.plots(ev, out / "plots")
    (out / EVAL_DONE).write_text(json.dumps({"run": step.run, "split": step.split}) + "\n")


def _pilot(plan: Plan) -> dict:
    def rows(run: str) -> dict:
        path = plan.eval_dir("validation", run) / "results.json"
        try:
            return json.loads(path.read_text())["rows"]
        except (OSError, KeyError, ValueError) as err:
            raise ExperimentError(f"pilot: cannot read {path}: {err}") from err

    return pilot_checks(rows(distillation_teacher(plan.preset)), rows("bhvit_s0"))
