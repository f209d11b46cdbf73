"""The README's quick start runs exactly as written (sim-town tiny: teacher -> student -> evaluate -> export), and
every ``--help`` example of every subcommand, nested ones included, parses; the cheap ones run, in the quick
start's working directory, after it."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import stat
from pathlib import Path

import pytest
import yaml

from biloc_core.cli import build_parser, main
from biloc_core.inference import load_localizer
from biloc_core.modelfile import save_model

from conftest import REPO, SHARED

QUICK_START_MARKER = "<!-- quick-start:"
#: Examples that are not run: they need downloads (NCLT, Oxford, community bags), bigger sim-town presets, several
#: processes or minutes of compute (all presets' complexity, the benchmarks, localize with K = 16 over two bags in
#: the training model). They are still parsed.
NOT_RUN_TOKENS = (
    "~",
    "nclt",
    "oxford",
    "simtown",
    "standard",
    "small",
    "drive.bag",
    "ouster_bag",
    "/tmp/",
    "loc/two_bags",
)
NOT_RUN_COMMANDS = ("complexity", "bench", "convert", "experiment")


def shell_commands(text: str) -> list[list[str]]:
    """The ``biloc`` command lines of a shell snippet or help epilog, as argv lists without the program name:
    backslash continuations joined, ``# comments`` and output redirections dropped, an environment assignment or a
    launcher before ``biloc`` (``BILOC_KERNEL_PATH=scalar biloc ...``, ``torchrun ... biloc ...``) skipped."""
    out = []
    for line in text.replace("\\\n", " ").splitlines():
        tokens = shlex.split(line, comments=True)
        progs = [i for i, t in enumerate(tokens) if t == "biloc" or t.endswith("/biloc")]
        if not progs:
            continue
        argv = tokens[progs[0] + 1 :]
        for stop in (">", "|", "2>"):
            if stop in argv:
                argv = argv[: argv.index(stop)]
        out.append(argv)
    return out


def readme_quick_start() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    block = text[text.index(QUICK_START_MARKER) :]
    block = block[block.index("```bash\n") + len("```bash\n") :]
    return shell_commands(block[: block.index("```")])


def help_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """``parser`` and every parser below it (subcommands, nested subcommands), depth first."""
    out = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                out += help_parsers(sub)
    return out


def help_examples() -> list[list[str]]:
    """Every example of every ``--help`` (top level, subcommands, nested), each once, in help order."""
    seen: dict[str, list[str]] = {}
    for p in help_parsers(build_parser()):
        for argv in shell_commands(p.epilog or ""):
            seen.setdefault(shlex.join(argv), argv)
    return list(seen.values())


def is_cheap(argv: list[str]) -> bool:
    if argv[:2] == ["experiment", "paper"] and "--dry-run" in argv:
        return True  # prints the plan, runs nothing
    return argv[0] not in NOT_RUN_COMMANDS and not any(t in a for a in argv for t in NOT_RUN_TOKENS)


@pytest.fixture(scope="module")
def quick_start(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The README quick start run in a fresh working directory laid out like a clone (config/, ../shared)."""
    import torch

    root = tmp_path_factory.mktemp("clone")
    work = root / "repo"
    work.mkdir()
    (work / "config").symlink_to(REPO / "config")
    (root / "shared").symlink_to(SHARED)
    threads, cwd, mask = torch.get_num_threads(), os.getcwd(), os.umask(0o022)
    torch.set_num_threads(1)
    os.chdir(work)
    try:
        commands = readme_quick_start()
        assert [c[0] for c in commands] == ["simulate", "train", "train", "evaluate", "export"]
        for argv in commands:
            assert main(argv) == 0, argv
    finally:
        os.chdir(cwd)
        os.umask(mask)
        torch.set_num_threads(threads)
    return work


def test_readme_quick_start_runs_as_written(quick_start: Path, tmp_path: Path) -> None:
    work = quick_start
    splits = yaml.safe_load((work / "data/tiny/splits.yaml").read_text())
    student = yaml.safe_load((work / "runs/tiny_biloc/config.yaml").read_text())
    # --data: the bags simulate wrote; --set train.teacher: from the working directory, not from config/
    assert student["data"]["bags"] == [str(work / "data/tiny" / b) for b in splits["train"]]
    assert student["data"]["val_bags"] == [str(work / "data/tiny" / b) for b in splits["validation"]]
    assert student["train"]["teacher"] == str(work / "runs/tiny_teacher")
    # the student keeps BHViT's own backbone (the teacher's patch stem is diffloc-t's alone)
    _, info = load_localizer(work / "runs/tiny_biloc")
    assert info.model.backbone.kind == "bhvit" and "stem" not in info.model.backbone.kwargs
    _, tinfo = load_localizer(work / "runs/tiny_teacher")
    assert tinfo.model.backbone.kwargs["stem"] == "patch"
    steps = [json.loads(x) for x in (work / "runs/tiny_biloc/metrics.jsonl").read_text().splitlines()]
    assert any(s.get("aux_grad_ratio", 0) > 0 for s in steps if s["kind"] == "step")  # distilled from the teacher
    rows = json.loads((work / "eval/tiny_biloc/results.json").read_text())["rows"]
    assert rows and (work / "eval/tiny_biloc/predictions/test_00.npz").is_file()
    _, dinfo = load_localizer(work / "models/tiny_biloc.deploy.safetensors")
    assert dinfo.model.name == "biloc-t"
    # checkpoints and model files are readable by others (0644 under umask 022), not safetensors' 0600
    for f in ("runs/tiny_biloc/checkpoint.safetensors", "runs/tiny_biloc/best.safetensors"):
        assert stat.S_IMODE((work / f).stat().st_mode) == 0o644, f
    assert stat.S_IMODE((work / "models/tiny_biloc.deploy.safetensors").stat().st_mode) == 0o644
    model, minfo = load_localizer(work / "runs/tiny_biloc")
    mask = os.umask(0o022)
    try:
        save_model(tmp_path / "tiny_biloc.safetensors", model, minfo)  # a model file
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "tiny_biloc.safetensors").stat().st_mode) == 0o644


def test_every_help_example_parses_and_the_cheap_ones_run(quick_start: Path, capsys) -> None:
    examples = help_examples()
    nested = {" ".join(a[:2]) for a in examples}
    assert {"convert nclt", "convert oxford", "convert bag", "experiment paper", "experiment results"} <= nested
    parser = build_parser()
    for argv in examples:
        try:
            parser.parse_args(argv)
        except SystemExit as err:  # argparse refused the example as written
            pytest.fail(f"biloc {shlex.join(argv)} does not parse: {capsys.readouterr().err} ({err})")
    done = {shlex.join(a) for a in readme_quick_start()}  # run by the fixture, in this working directory
    to_run = [a for a in examples if is_cheap(a) and shlex.join(a) not in done]
    to_run.sort(key=lambda a: a[0] == "simulate")  # rewriting the data last
    import torch

    threads, cwd = torch.get_num_threads(), os.getcwd()
    torch.set_num_threads(1)
    os.chdir(quick_start)
    try:
        for argv in to_run:
            rc = main(argv)
            assert rc == 0, f"biloc {shlex.join(argv)} -> exit {rc}: {capsys.readouterr().err[-2000:]}"
    finally:
        os.chdir(cwd)
        torch.set_num_threads(threads)
    commands = sorted({a[0] for a in to_run})
    assert commands == ["evaluate", "experiment", "export", "info", "localize", "score", "simulate", "train"], commands
    assert len(to_run) >= 10
