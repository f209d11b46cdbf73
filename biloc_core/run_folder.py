"""A training run's folder: the metrics log (``metrics.jsonl``) and the description of the code that wrote it
(``git.json``). Its other files (``config.yaml``, the checkpoints) are written by :func:`biloc_core.train.train` and
:mod:`biloc_core.checkpoint`."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

METRICS = "metrics.jsonl"


def git_description(path: str | os.PathLike | None = None) -> dict[str, Any]:
    """{"commit": hash or None, "dirty": bool or None} of the repository holding this package."""
    here = os.fspath(path) if path else os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=False
        )
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    sha = commit.stdout.strip() if commit.returncode == 0 else None
    return {"commit": sha, "dirty": bool(status.stdout.strip()) if status.returncode == 0 else None}


class MetricsLog:
    """The ``metrics.jsonl`` writer: one JSON object a line, appended (``enabled`` False: rank > 0 writes nothing).
    ``keep_until_step``: on resume, the lines after the checkpoint's step are dropped; None: a fresh log."""

    def __init__(self, path: Path, enabled: bool, keep_until_step: int | None) -> None:
        self.path = path
        self.enabled = enabled
        if enabled and keep_until_step is not None and path.exists():
            kept = [
                line for line in path.read_text().splitlines() if json.loads(line).get("step", 0) <= keep_until_step
            ]
            path.write_text("".join(k + "\n" for k in kept))
        elif enabled and keep_until_step is None and path.exists():
            path.unlink()

    def write(self, rec: dict[str, Any]) -> None:
        if self.enabled:
            with open(self.path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(rec) + "\n")
