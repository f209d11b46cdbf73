"""The comparison plan (biloc_core.experiment): structure, dependencies, skipping / resuming, the pilot gate; and the
results builder (biloc_core.results) on synthetic stored predictions."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from biloc_core.cli import main
from biloc_core.errors import ExperimentError
from biloc_core.evaluate import Predictions
from biloc_core.experiment import (
    FP_TEACHER,
    PROFILES,
    TEACHER_OVERRIDES,
    Backend,
    build_plan,
    check_order,
    distillation_teacher,
    estimate_minutes,
    execute,
    pilot_checks,
    select,
    step_status,
    train_frames,
)
from biloc_core.geometry import quat_from_euler
from biloc_core.results import (
    CORRECTED_LABELS,
    DEVIATIONS,
    augmentation_deviation,
    build_results,
    distilled_teacher,
    markdown_pilot,
    teacher_deviation,
)

from synthetic_drives import tiny_recipe, write_drive

RECIPE = Path(__file__).resolve().parents[1] / "config" / "simtown.yaml"


def rows(model: float, retrieval: float | None = None, meanpose: float | None = None) -> dict:
    def tab(v: float) -> dict:
        return {"sequences": {"val_00": {"mean_t_m": v}}, "average": {"mean_t_m": v, "mean_r_deg": 1.0}}

    out = {"model (K=1)": tab(model)}
    if retrieval is not None:
        out["Scan Context retrieval"] = tab(retrieval)
    if meanpose is not None:
        out["mean training pose"] = tab(meanpose)
    return out


# --- plan -----------------------------------------------------------------------------------------------------------


def test_plan_holds_the_comparison_in_dependency_order(tmp_path) -> None:
    plan = build_plan(tmp_path, "standard", seeds=3)
    names = [s.name for s in plan.steps]
    check_order(plan.steps)  # every dependency earlier, names unique
    trains = {s.run: s for s in plan.steps if s.kind == "train"}
    assert set(trains) == {
        "bhvit_fp",
        "teacher",
        "bhvit_s0",
        "bhvit_s1",
        "bhvit_s2",
        "biloc_s0",
        "biloc_s1",
        "biloc_s2",
        "reactnet",
        "binaryvit",
        "biloc_l1_0.4_l2_0.05",
        "biloc_l1_1.6_l2_0.05",
        "biloc_l1_0.8_l2_0",
        "biloc_l1_0.8_l2_0.2",
    }
    # standard's teacher is BHViT's full-precision twin: the pilot measures against it and BiLoc distils from it;
    # DiffLoc-t (the recipe's model) stays as the baseline run "teacher", with the same teacher recipe
    assert distillation_teacher("standard") == "bhvit_fp" and distillation_teacher("small") == "teacher"
    assert "model.preset=bhvit-fp-t" in trains["bhvit_fp"].overrides
    assert not any(o.startswith("model.preset") for o in trains["teacher"].overrides)
    assert set(trains["bhvit_fp"].overrides) ^ set(trains["teacher"].overrides) == {*FP_TEACHER, *TEACHER_OVERRIDES}
    assert trains["teacher"].group == "main" and "pilot" in trains["teacher"].depends
    # the pilot: the teacher + seed-0 BHViT on the validation drives, before every other training run
    assert plan.step("pilot").depends == ("eval/validation/bhvit_fp", "eval/validation/bhvit_s0")
    assert names.index("pilot") < min(names.index(f"train/{r}") for r in ("reactnet", "binaryvit", "biloc_s0"))
    for run in ("teacher", "reactnet", "binaryvit", "bhvit_s1", "biloc_s2"):
        assert "pilot" in trains[run].depends
    assert "train/bhvit_fp" in trains["biloc_s1"].depends
    # every run is scored on the test drives after the pilot
    for run in trains:
        ev = plan.step(f"eval/test/{run}")
        assert ev.split == "test" and set(ev.depends) == {f"train/{run}", "pilot"}
    # same data and epochs for all students; only BiLoc has the auxiliary objective with the teacher
    std = PROFILES["standard"]
    for run, s in trains.items():
        epochs = std.teacher_epochs if run in ("teacher", "bhvit_fp") else std.student_epochs
        assert f"train.epochs={epochs}" in s.overrides
        assert ("aux.enabled=true" in s.overrides) == run.startswith("biloc")
        # DiffLoc-t's pose head stands in for DINOv2; the twin and the students: the paper's losses
        assert ("train.pose_head_weight=1.0" in s.overrides) == (run == "teacher")
    assert f"train.teacher={(tmp_path / 'runs' / 'bhvit_fp').absolute()}" in trains["biloc_s0"].overrides
    assert "model.preset=reactnet-t" in trains["reactnet"].overrides
    assert {trains[f"bhvit_s{i}"].seed for i in range(3)} == {0, 1, 2}
    # optional ablation runs are left out unless asked for; --only pulls in dependencies
    default = {s.name for s in select(plan)}
    assert "train/biloc_l1_0.4_l2_0.05" not in default and "eval/test/biloc_s2" in default
    assert "train/biloc_l1_0.4_l2_0.05" in {s.name for s in select(plan, include_optional=True)}
    only = [s.name for s in select(plan, ["biloc_s1"])]
    assert only == [
        "data",
        "train/bhvit_fp",
        "eval/validation/bhvit_fp",
        "train/bhvit_s0",
        "eval/validation/bhvit_s0",
        "pilot",
        "train/biloc_s1",
        "eval/test/biloc_s1",
    ]
    with pytest.raises(ExperimentError, match="no such run"):
        select(plan, ["resnet"])
    small = build_plan(tmp_path, "small", seeds=1, ablation=False)  # small keeps DiffLoc-t as its teacher
    assert small.step("pilot").depends == ("eval/validation/teacher", "eval/validation/bhvit_s0")
    assert f"train.teacher={(tmp_path / 'runs' / 'teacher').absolute()}" in small.step("train/biloc_s0").overrides
    one_seed = build_plan(tmp_path, "tiny", seeds=1, ablation=False)
    assert [s.run for s in one_seed.steps if s.kind == "train"] == [
        "teacher",
        "bhvit_s0",
        "reactnet",
        "binaryvit",
        "biloc_s0",
    ]


def test_check_order_rejects_a_dependency_after_its_step(tmp_path) -> None:
    plan = build_plan(tmp_path, "tiny", seeds=1)
    swapped = [plan.steps[1], plan.steps[0], *plan.steps[2:]]
    with pytest.raises(ExperimentError, match="do not come before"):
        check_order(swapped)


# --- pilot checks ---------------------------------------------------------------------------------------------------


def test_pilot_checks_pass_and_fail() -> None:
    ok = pilot_checks(rows(2.0, retrieval=5.0, meanpose=40.0), rows(2.7))
    assert ok["passed"] and [c["passed"] for c in ok["checks"]] == [True, True, True]
    assert ok["errors_m"] == {"teacher": 2.0, "scan_context": 5.0, "mean_pose": 40.0, "bhvit": 2.7}
    close = pilot_checks(rows(2.0, retrieval=5.0, meanpose=40.0), rows(2.5))  # 1.25x < 1.3x
    assert not close["passed"] and [c["passed"] for c in close["checks"]] == [True, True, False]
    bad = pilot_checks(rows(6.0, retrieval=5.0, meanpose=4.0), rows(9.0))
    assert [c["passed"] for c in bad["checks"]] == [False, False, True]
    nan = pilot_checks(rows(float("nan"), retrieval=5.0, meanpose=40.0), rows(9.0))
    assert not nan["checks"][0]["passed"]
    with pytest.raises(ExperimentError, match="no row 'Scan Context retrieval'"):
        pilot_checks(rows(2.0), rows(3.0))
    assert "split_m" not in ok  # no seen / novel rows in the evaluations: no split


def test_pilot_records_the_seen_and_novel_errors_beside_its_checks() -> None:
    def split(rows_: dict, prefix: str, seen: float, novel: float) -> dict:
        for part, v in (("seen", seen), ("novel", novel)):
            rows_[f"{prefix}, {part}"] = {
                "sequences": {},
                "average": {"mean_t_m": v, "n": 92 if part == "seen" else 88},
            }
        return rows_

    teacher = split(
        split(rows(65.0, retrieval=54.0, meanpose=100.0), "model (K=1)", 50.0, 81.0),
        "Scan Context retrieval",
        2.4,
        108.0,
    )
    bhvit = split(rows(67.0), "model (K=1)", 55.0, 80.0)
    res = pilot_checks(teacher, bhvit)
    assert [c["passed"] for c in res["checks"]] == [False, True, False]  # the checks are unchanged
    assert res["split_m"] == {
        "seen": {"teacher": 50.0, "scan_context": 2.4, "bhvit": 55.0, "n": 92},
        "novel": {"teacher": 81.0, "scan_context": 108.0, "bhvit": 80.0, "n": 88},
    }
    # teacher < retrieval where (1 - f)(2.4 - 50) + f(108 - 81) > 0: f > 47.6 / 74.6; BHViT >= 1.3 x teacher for no f
    window = res["novel_share_window"]
    assert window["teacher_beats_retrieval"] == pytest.approx([47.6 / 74.6, 1.0])
    assert window["binarization_costs"] is None and window["both"] is None
    text = markdown_pilot(res)
    assert (
        "| seen | 92 | 50.00 m | 2.40 m | 55.00 m |" in text and "| novel | 88 | 81.00 m | 108.00 m | 80.00 m |" in text
    )
    assert "teacher beats retrieval 0.64-1.00, binarization costs no share, both no share" in text
    # a student 2 x the teacher on seen frames: the two checks pass together for novel shares in a narrow band
    bhvit2 = split(rows(60.0), "model (K=1)", 16.0, 80.0)
    teacher2 = split(
        split(rows(40.0, retrieval=54.0, meanpose=100.0), "model (K=1)", 8.0, 81.0), "Scan Context retrieval", 2.4, 108
    )
    w2 = pilot_checks(teacher2, bhvit2)["novel_share_window"]
    lo, hi = 5.6 / (5.6 + 27.0), 5.6 / (5.6 + 25.3)  # 0.172-0.181
    assert w2["teacher_beats_retrieval"] == pytest.approx([lo, 1.0])
    assert w2["binarization_costs"] == pytest.approx([0.0, hi]) and w2["both"] == pytest.approx([lo, hi])


# --- execution with a recording backend -----------------------------------------------------------------------------


class FakeLab:
    """Backend that records calls and writes the marker files the real calls would write."""

    def __init__(self, errors_m: dict[str, float], interrupt: str | None = None) -> None:
        self.calls: list[tuple] = []
        self.errors_m = errors_m
        self.interrupt = interrupt

    def backend(self) -> Backend:
        return Backend(simulate=self.simulate, train=self.train, evaluate=self.evaluate)

    def simulate(self, preset: str, out: Path) -> None:
        self.calls.append(("simulate", preset))
        out.mkdir(parents=True)
        for d in ("train_00", "val_00", "test_00"):
            (out / d).mkdir()
        doc = {"train": ["train_00"], "validation": ["val_00"], "test": ["test_00"]}
        (out / "splits.yaml").write_text(yaml.safe_dump(doc))

    def train(self, cfg, run_dir, resume=False):
        run = Path(run_dir).name
        self.calls.append(("train", run, resume, cfg))
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        (Path(run_dir) / "checkpoint.safetensors").write_bytes(b"x")
        if run == self.interrupt:
            self.interrupt = None
            raise KeyboardInterrupt
        return SimpleNamespace(epochs_done=cfg.train.epochs, global_step=10, best_val_t_m=1.0)

    def evaluate(self, model, bags, out, train_bags=None, cache_dir=None):
        run = Path(model).name
        self.calls.append(("evaluate", run, Path(out).parent.name, tuple(bags), tuple(train_bags)))
        Path(out).mkdir(parents=True, exist_ok=True)
        e = self.errors_m
        r = rows(e.get(run, 3.0), retrieval=e["retrieval"], meanpose=e["meanpose"])
        (Path(out) / "results.json").write_text(json.dumps({"rows": r}))


def test_execute_skips_done_steps_and_resumes_an_interrupted_run(tmp_path) -> None:
    plan = build_plan(tmp_path / "exp", "tiny", seeds=2)
    lab = FakeLab({"teacher": 2.0, "bhvit_s0": 3.0, "retrieval": 5.0, "meanpose": 40.0}, interrupt="binaryvit")
    steps = select(plan)
    with pytest.raises(KeyboardInterrupt):
        execute(plan, steps, RECIPE, backend=lab.backend())
    assert step_status(plan, plan.step("train/binaryvit")) == "partial"
    assert step_status(plan, plan.step("train/reactnet")) == "done"
    pilot = json.loads((tmp_path / "exp" / "pilot.json").read_text())
    assert pilot["passed"] and pilot["errors_m"]["bhvit"] == 3.0
    first = list(lab.calls)
    assert first[0] == ("simulate", "tiny")
    teacher_cfg = next(c[3] for c in first if c[:2] == ("train", "teacher"))
    data = (tmp_path / "exp" / "data").absolute()
    assert teacher_cfg.data.bags == [str(data / "train_00")] and teacher_cfg.data.val_bags == [str(data / "val_00")]
    assert teacher_cfg.train.epochs == PROFILES["tiny"].teacher_epochs and teacher_cfg.train.stage == "teacher"
    assert teacher_cfg.data.cache_dir == str((tmp_path / "exp" / "cache").absolute())
    val = [c for c in first if c[0] == "evaluate" and c[2] == "validation"]
    assert [c[1] for c in val] == ["teacher", "bhvit_s0"] and val[0][3] == (str(data / "val_00"),)
    assert all(c[4] == (str(data / "train_00"),) for c in first if c[0] == "evaluate")

    lab.calls.clear()
    done = execute(plan, steps, RECIPE, backend=lab.backend())
    trains = [c[1:3] for c in lab.calls if c[0] == "train"]
    assert trains[0] == ("binaryvit", True)  # resumed from its checkpoint
    assert [r for r, _ in trains] == ["binaryvit", "biloc_s0", "bhvit_s1", "biloc_s1"]
    assert all(not resume for _, resume in trains[1:])
    assert done["train/teacher"] == "skipped" and done["data"] == "skipped" and done["train/binaryvit"] == "resumed"
    biloc = next(c[3] for c in lab.calls if c[:2] == ("train", "biloc_s1"))
    assert biloc.aux.enabled and biloc.train.seed == 1 and biloc.model.preset == "biloc-t"
    assert biloc.train.teacher == str((tmp_path / "exp" / "runs" / "teacher").absolute())

    lab.calls.clear()
    done = execute(plan, steps, RECIPE, backend=lab.backend())
    assert lab.calls == [] and set(done.values()) == {"skipped"}
    stored = json.loads((tmp_path / "exp" / "plan.json").read_text())
    assert [s["name"] for s in stored["steps"]] == [s.name for s in plan.steps]


def test_a_failed_pilot_stops_the_plan_unless_forced(tmp_path) -> None:
    plan = build_plan(tmp_path / "exp", "tiny", seeds=1)
    lab = FakeLab({"teacher": 2.0, "bhvit_s0": 2.2, "retrieval": 5.0, "meanpose": 40.0})  # BHViT only 1.1x
    with pytest.raises(ExperimentError, match=r"binarization costs \(BHViT >= 1.3 x teacher"):
        execute(plan, select(plan), RECIPE, backend=lab.backend())
    assert not json.loads((tmp_path / "exp" / "pilot.json").read_text())["passed"]
    assert not any(c[:2] == ("train", "reactnet") for c in lab.calls)
    with pytest.raises(ExperimentError, match="--force"):  # a stored failed pilot still stops a rerun
        execute(plan, select(plan), RECIPE, backend=lab.backend())
    done = execute(plan, select(plan), RECIPE, backend=lab.backend(), force=True)
    assert done["train/reactnet"] == "ran" and done["pilot"] == "skipped"


def test_dry_run_prints_the_plan_and_status(tmp_path, capsys) -> None:
    out = tmp_path / "exp"
    (out / "runs" / "teacher").mkdir(parents=True)
    (out / "runs" / "teacher" / "checkpoint.safetensors").write_bytes(b"x")
    assert main(["experiment", "paper", "--preset", "tiny", "--out", str(out), "--seeds", "1", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    teacher = next(line for line in lines if " train/teacher " in line)
    assert teacher.startswith("* partial") and "train.stage=teacher" in teacher
    assert next(line for line in lines if " data " in line).startswith("* pending")
    assert next(line for line in lines if "train/biloc_l1_0.4_l2_0.05" in line).startswith("  pending")
    assert not (out / "data").exists()  # a dry run writes nothing
    assert "34 training frames, nominal, no data yet" in lines[-1]


def test_estimates_follow_epochs_frames_and_throughput(tmp_path) -> None:
    plan = build_plan(tmp_path, "standard", seeds=1)
    frames, counted = train_frames(plan)
    assert (frames, counted) == (850, False)
    # 16 epochs x 850 windows at 14.8 windows/s; the teacher the same epochs at 3.37 windows/s
    assert estimate_minutes(plan, plan.step("train/bhvit_s0"), frames) == pytest.approx(16 * 850 / 14.8 / 60)
    assert estimate_minutes(plan, plan.step("train/teacher"), frames) == pytest.approx(16 * 850 / 3.37 / 60)
    assert estimate_minutes(plan, plan.step("pilot"), frames) is None
    tiny = build_plan(tmp_path / "t", "tiny", seeds=1)  # the step cap (4 x batch 16) bounds the windows per epoch
    assert estimate_minutes(tiny, tiny.step("train/bhvit_s0"), 1000) == pytest.approx(2 * 64 / 14.8 / 60)


# --- a real tiny plan slice: train + evaluate through the library ---------------------------------------------------


def test_real_teacher_run_is_trained_evaluated_and_then_skipped(tmp_path, one_thread) -> None:
    out = tmp_path / "exp"
    data = out / "data"
    write_drive(data / "train_00", 24)
    write_drive(data / "val_00", 20, x0=2.0)
    write_drive(data / "test_00", 20, x0=4.0)
    (data / "splits.yaml").write_text(
        yaml.safe_dump({"train": ["train_00"], "validation": ["val_00"], "test": ["test_00"]})
    )
    recipe = tiny_recipe([], epochs=1, max_steps_per_epoch=2)
    del recipe["data"]["bags"]
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(recipe))
    plan = build_plan(
        out, "tiny", seeds=1, extra=["train.epochs=1", "train.max_steps_per_epoch=2", "train.val_every=0"]
    )
    steps = [plan.step("data"), plan.step("train/teacher"), plan.step("eval/validation/teacher")]
    done = execute(plan, steps, tmp_path / "tiny.yaml", eval_kwargs={"ddim_steps": 2})
    assert done == {"data": "skipped", "train/teacher": "ran", "eval/validation/teacher": "ran"}
    assert json.loads((out / "runs" / "teacher" / "finished.json").read_text())["epochs"] == 1
    res = json.loads((out / "eval" / "validation" / "teacher" / "results.json").read_text())
    assert {"model (K=1)", "mean training pose", "Scan Context retrieval"} <= set(res["rows"])
    assert (out / "eval" / "validation" / "teacher" / "predictions" / "val_00.npz").exists()
    again = execute(plan, steps, tmp_path / "tiny.yaml")
    assert set(again.values()) == {"skipped"}


# --- results builder ------------------------------------------------------------------------------------------------


def write_predictions(
    path: Path,
    name: str,
    t_err: np.ndarray,
    yaw_err_deg: np.ndarray,
    baselines: bool,
    passes: np.ndarray | None = None,
) -> None:
    """Predictions whose position errors are ``t_err`` (m, along x) and orientation errors ``yaw_err_deg``."""
    n = len(t_err)
    t_gt = np.column_stack([np.arange(n, dtype=np.float64), np.zeros(n), np.zeros(n)])
    q_gt = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    t_hat = t_gt + np.column_stack([t_err, np.zeros(n), np.zeros(n)])
    q_hat = np.stack([quat_from_euler(0.0, 0.0, np.radians(y)) for y in yaw_err_deg])
    extra = {}
    if baselines:
        extra = {
            "t_meanpose": t_gt + 10.0 / np.sqrt(3.0),
            "q_meanpose": q_gt.copy(),
            "t_retrieval": t_gt + np.array([4.0, 0.0, 0.0]),
            "q_retrieval": q_gt.copy(),
            "t_shuffled": t_gt + np.array([0.0, 25.0, 0.0]),
            "q_shuffled": q_gt.copy(),
        }
    p = Predictions(name, np.arange(n), np.arange(n, dtype=np.int64), t_gt, q_gt, t_hat[:, None], q_hat[:, None], extra)
    if passes is not None:
        p.passes, p.seen = passes, passes > 0
    path.mkdir(parents=True, exist_ok=True)
    p.save_npz(path / f"{name}.npz")


def test_results_builder_recomputes_the_tables_from_predictions(tmp_path) -> None:
    exp = tmp_path / "exp"
    plan = build_plan(exp, "tiny", seeds=2)
    exp.mkdir()
    (exp / "plan.json").write_text(json.dumps(plan.to_dict()))
    rng = np.random.default_rng(0)
    truth: dict[str, dict[str, tuple[float, float]]] = {}
    for run in ("teacher", "bhvit_s0", "bhvit_s1", "biloc_s0", "biloc_s1", "biloc_l1_0.4_l2_0.05"):
        truth[run] = {}
        for seq in ("test_00", "test_01"):
            te = rng.uniform(0.5, 3.0, 15)
            ye = rng.uniform(0.5, 5.0, 15)
            write_predictions(exp / "eval" / "test" / run / "predictions", seq, te, ye, baselines=run == "teacher")
            truth[run][seq] = (te.mean(), ye.mean())
    (exp / "eval" / "test" / "teacher" / "plots").mkdir()
    (exp / "eval" / "test" / "teacher" / "plots" / "trajectory_test_00.png").write_bytes(b"png")
    # validation curves: epoch 1 written twice (a resumed run repeats it; the last record counts)
    curve = [(0, 9.0), (1, 7.0), (1, 6.0), (2, 6.5)]
    (exp / "runs" / "bhvit_s0").mkdir(parents=True)
    (exp / "runs" / "bhvit_s0" / "metrics.jsonl").write_text(
        "\n".join(json.dumps({"kind": "epoch", "epoch": e, "val_mean_t_m": v}) for e, v in curve)
        + '\n{"kind": "step", "step": 3, "loss": 0.5}\n'
    )
    (exp / "runs" / "bhvit_s0" / "config.yaml").write_text(
        yaml.safe_dump({"train": {"batch_size": 8, "epochs": 30}, "augment": {"enabled": False}})
    )
    md = tmp_path / "docs" / "RESULTS.md"
    costs = {"bhvit-t": {"params_m": 0.05, "ops_g": 0.002, "memory_mb": 0.2, "scan_ops_g": 0.001}}
    res = build_results(exp, md, "abc123", costs)
    assert res["validation_curves"] == {"bhvit_s0": [[0, 9.0], [1, 6.0], [2, 6.5]]}
    assert (tmp_path / "docs" / "RESULTS_validation_curves.png").read_bytes()[:4] == b"\x89PNG"

    assert res["sequences"] == ["test_00", "test_01"]
    acc = res["accuracy"]
    bh = acc["BHViT"]
    seq_t = [truth["bhvit_s0"]["test_01"][0], truth["bhvit_s1"]["test_01"][0]]
    assert bh["test_01"]["t_m"] == pytest.approx(np.mean(seq_t), abs=1e-6)
    assert bh["test_01"]["t_std"] == pytest.approx(np.std(seq_t, ddof=1), abs=1e-6)
    avg_r = [np.mean([truth[r][s][1] for s in ("test_00", "test_01")]) for r in ("biloc_s0", "biloc_s1")]
    assert acc["BiLoc (BHViT + aux)"]["average"]["r_deg"] == pytest.approx(np.mean(avg_r), abs=1e-5)
    assert acc["BiLoc (BHViT + aux)"]["average"]["seeds"] == 2
    t_teacher = acc["DiffLoc (real-valued)"]["average"]
    assert t_teacher["t_std"] is None and t_teacher["seeds"] == 1
    assert "ReActNet" not in acc and set(res["missing"]) == {"reactnet", "binaryvit"}
    assert res["baselines"]["mean training pose"]["average"]["t_m"] == pytest.approx(10.0)
    assert res["baselines"]["Scan Context retrieval"]["test_00"]["t_m"] == pytest.approx(4.0)
    assert set(res["controls"]) == {"DiffLoc (real-valued), shuffled features"}  # only its predictions have one
    assert res["controls"]["DiffLoc (real-valued), shuffled features"]["average"]["t_m"] == pytest.approx(25.0)
    abl = {a["run"]: a for a in res["ablation"]}
    assert abl["biloc_l1_0.4_l2_0.05"]["lambda1"] == 0.4 and abl["biloc_s0"]["lambda1"] == 0.8
    want = np.mean([truth["biloc_l1_0.4_l2_0.05"][s][0] for s in ("test_00", "test_01")])
    assert abl["biloc_l1_0.4_l2_0.05"]["t_m"] == pytest.approx(want, abs=1e-6)

    text = md.read_text()
    assert "`abc123`" in text and "## Deviations from the paper" in text
    assert all(d in text for d in DEVIATIONS)
    # the scale as trained: bhvit_s0's stored config, the other runs' plan overrides (tiny: epochs 2, no batch -> out)
    assert "sim-town `tiny` instead of Oxford / NCLT (students: batch 8, 30 epochs; the paper: batch 50" in text
    # augmentation as trained: only bhvit_s0's config says (off); the others are unknown and left out
    assert (
        "No augmentation: every run trained with `augment.enabled` false" in text and "corrected augmentation" in text
    )
    # which teacher BiLoc distilled from, read from the plan's pilot: tiny's DiffLoc-t; standard's full-precision BHViT
    assert "Teacher: BiLoc distils from the real-valued DiffLoc-t run (`teacher`)" in text
    standard = build_plan(exp, "standard", seeds=1).to_dict()
    assert distilled_teacher(standard) == "bhvit_fp" and distilled_teacher({"steps": []}) is None
    assert teacher_deviation(standard).startswith("Teacher: BiLoc distils from `bhvit_fp`, BHViT's full-precision")
    runs = [{"run": "a", "overrides": ["augment.enabled=true"]}, {"run": "b", "overrides": ["augment.enabled=false"]}]
    assert augmentation_deviation(exp, runs).endswith("augmented runs: a; the others trained without augmentation.")
    assert augmentation_deviation(exp, runs[:1]) == CORRECTED_LABELS
    m, s = np.mean(seq_t), np.std(seq_t, ddof=1)
    assert f"{m:.2f} ± {s:.2f} m" in text
    assert "| bhvit-t | 0.050 | 0.0020 | 0.200 | 0.0010 | 3.01 / 0.17 |" in text
    assert "No pilot result" in text
    assert res["by_passes"] == {} and "do not store passes" in text
    assert "## Feature-use control" in text and "25.00" in text
    assert "](../exp/eval/test/teacher/plots/trajectory_test_00.png)" in text
    assert "| biloc_l1_0.4_l2_0.05 | 0.4 | 0.05 |" in text
    assert "![ablation](RESULTS_ablation.png)" in text
    assert (tmp_path / "docs" / "RESULTS_ablation.png").read_bytes()[:4] == b"\x89PNG"
    assert "| bhvit_s0 | 3 | 6.00 (1) | 6.50 |" in text and "(RESULTS_validation_curves.png)" in text


def test_results_pool_the_test_frames_by_training_passes(tmp_path) -> None:
    exp = tmp_path / "exp"
    exp.mkdir()
    (exp / "plan.json").write_text(json.dumps(build_plan(exp, "tiny", seeds=2).to_dict()))
    rng = np.random.default_rng(1)
    passes = {"test_00": np.array([0, 1, 1, 2, 2, 2, 0, 1]), "test_01": np.array([2, 2, 0, 0, 1, 2])}
    pooled: dict[str, list[float]] = {"0": [], "1": [], "2": []}
    for run in ("teacher", "bhvit_s0", "bhvit_s1"):
        errs = {}
        for seq, n in passes.items():
            errs[seq] = rng.uniform(0.5, 30.0, len(n))
            write_predictions(
                exp / "eval" / "test" / run / "predictions", seq, errs[seq], np.ones(len(n)), run == "teacher", n
            )
        if run != "teacher":
            e, n = np.concatenate(list(errs.values())), np.concatenate(list(passes.values()))
            for k in pooled:
                pooled[k].append(float(e[n == int(k)].mean()))
    res = build_results(exp, exp / "RESULTS.md", None)
    tab = res["by_passes"]
    cols = ["novel (4 frames)", "1 pass (4 frames)", "2 passes (6 frames)"]
    assert list(tab["BHViT"]) == cols and "average" not in tab["BHViT"]
    for col, k in zip(cols, ("0", "1", "2"), strict=True):
        assert tab["BHViT"][col]["t_m"] == pytest.approx(np.mean(pooled[k]), abs=1e-6)
        assert tab["BHViT"][col]["t_std"] == pytest.approx(np.std(pooled[k], ddof=1), abs=1e-6)
        assert tab["BHViT"][col]["seeds"] == 2
    assert tab["Scan Context retrieval"]["2 passes (6 frames)"]["t_m"] == pytest.approx(4.0)
    assert tab["mean training pose"]["novel (4 frames)"]["t_m"] == pytest.approx(10.0)
    text = (exp / "RESULTS.md").read_text()
    assert "## By training passes" in text and "| Method | seeds | novel (4 frames) | 1 pass (4 frames) |" in text


def test_results_state_a_failed_pilot(tmp_path) -> None:
    exp = tmp_path / "exp"
    exp.mkdir()
    (exp / "plan.json").write_text(json.dumps(build_plan(exp, "tiny", seeds=1).to_dict()))
    pilot = pilot_checks(rows(2.0, retrieval=5.0, meanpose=40.0), rows(2.2))
    (exp / "pilot.json").write_text(json.dumps(pilot))
    res = build_results(exp, exp / "RESULTS.md", None)
    text = (exp / "RESULTS.md").read_text()
    assert "FAILED (the plan was forced on)" in text and "2.20 m vs 2.60 m: FAIL" in text
    assert "`unknown`" in text and "Not measured" in text and len(res["missing"]) == 5


def test_results_cli_needs_a_plan(tmp_path, capsys) -> None:
    assert main(["experiment", "results", "--out", str(tmp_path), "--no-costs"]) == 2
    assert "no experiment plan" in capsys.readouterr().err
