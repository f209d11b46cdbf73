"""``make demo``: the installed localizer with the shipped default model on the sim-town demo drive.

    python scripts/demo.py [--rate R] [--out results/demo] [--data data/demo] [--model FILE]

Steps (each timed; a progress line while it runs):

1. generate the sim-town ``demo`` preset into DATA (once: the demo drive and the training drives it is scored
   against, byte-identical to the default model's training data; skipped when DATA/splits.yaml exists);
2. ``python -m colcon build --packages-select biloc_ros`` into build/ and install/ (incremental on later runs);
3. start the INSTALLED ``localizer`` (install/biloc_ros/lib/biloc_ros/localizer, as ``ros2 run`` finds it) with an
   empty ``model`` parameter (the package's default model, from share/biloc_ros/models; ``--model`` passes another)
   and ``use_sim_time``;
4. start ``record`` of /pose, /pose_hypotheses and /diagnostics;
5. ``replay --clock`` the demo drive into it at RATE;
6. stop record and the node (SIGINT), ``biloc score`` the recording against the drive's ground truth with the
   training drives (training passes, the mean-pose and Scan Context baselines);
7. write OUT (report.md, summary.json, trajectory.png, error_cdf.png: :mod:`biloc_core.demo_report`), print the
   summary and where the report is.

A failed step ends the demo with exit status 1, one ``demo: error:`` line naming the step, and the tail of the
node's log (OUT/logs/localizer.log). DDS stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set);
ROS_DOMAIN_ID is the environment's.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PKG = "biloc_ros"
TOPICS = ("/pose", "/pose_hypotheses", "/diagnostics")
START_TIMEOUT_S = 120.0  # the node loads torch and the model; on a busy 2-core machine this takes a while
STOP_TIMEOUT_S = 20.0
DRAIN_S = 3.0  # after the replay: the last scan's decode and one more /diagnostics (1 Hz)


class DemoError(RuntimeError):
    """A step failed; the message says which and why."""


class Progress:
    """One status line: ``[step i/n] what (elapsed)``, redrawn in place on a terminal, printed per step otherwise."""

    def __init__(self, total: int) -> None:
        self.total, self.i, self.t0 = total, 0, time.monotonic()
        self.tty = sys.stdout.isatty()
        self.what = ""

    def step(self, what: str) -> None:
        self.i += 1
        self.what = what
        self.t0 = time.monotonic()
        self.show()
        if not self.tty:
            print(f"[demo {self.i}/{self.total}] {what}", flush=True)

    def show(self, detail: str = "") -> None:
        if self.tty:
            line = f"[demo {self.i}/{self.total}] {self.what} ({time.monotonic() - self.t0:.0f} s) {detail}"
            print("\r" + line[:150].ljust(150), end="", flush=True)

    def done(self) -> None:
        if self.tty:
            print(flush=True)


class Child:
    """A started executable, its merged output written to ``log`` (and kept for the error tail)."""

    def __init__(self, name: str, cmd: Sequence[str], env: dict[str, str], log: Path) -> None:
        self.name, self.cmd, self.log = name, [str(c) for c in cmd], log
        self.fh = open(log, "w", encoding="utf-8")  # noqa: SIM115 - closed in stop()
        self.lines: list[str] = []
        self.popen = subprocess.Popen(
            self.cmd,
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            self.fh.write(line)
            self.fh.flush()

    def seen(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def wait_for(self, texts: Sequence[str], timeout: float, progress: Progress) -> None:
        """Until every one of ``texts`` appeared in the output; DemoError when the process ends or time runs out."""
        deadline = time.monotonic() + timeout
        while not all(self.seen(t) for t in texts):
            if self.popen.poll() is not None:
                raise DemoError(f"{self.name} exited with status {self.popen.returncode} before it was ready")
            if time.monotonic() > deadline:
                missing = [t for t in texts if not self.seen(t)]
                raise DemoError(f"{self.name} was not ready after {timeout:.0f} s (no {missing!r} in its log)")
            progress.show()
            time.sleep(0.2)

    def stop(self) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; the exit status."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.popen.poll() is not None:
                break
            self.popen.send_signal(sig)
            try:
                self.popen.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                continue
        self.popen.wait()
        self._reader.join(5)
        self.fh.close()
        return int(self.popen.returncode)

    def tail(self, n: int = 25) -> str:
        return "\n".join(self.lines[-n:])


def _site_packages(prefix: Path) -> Path:
    return prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


def ros_env(install: Path) -> dict[str, str]:
    """os.environ plus what ``source install/setup.bash`` adds for biloc_ros, localhost-only DDS, the package's
    large shared-memory Fast DDS profile (clouds reach best-effort subscribers), unbuffered Python."""
    prefix = install / PKG
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), env.get("AMENT_PREFIX_PATH") or sys.prefix])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_site_packages(prefix)), env.get("PYTHONPATH")) if p)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(prefix / "share" / PKG / "config" / "fastdds_shm.xml"))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_step(cmd: Sequence[str], log: Path, progress: Progress, env: dict[str, str] | None = None) -> None:
    """Run ``cmd`` to its end with its output in ``log``; DemoError with the output's tail when it fails."""
    with open(log, "w", encoding="utf-8") as fh:
        p = subprocess.Popen([str(c) for c in cmd], cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT)
        while p.poll() is None:
            progress.show()
            time.sleep(0.5)
    if p.returncode != 0:
        tail = "\n".join(log.read_text(encoding="utf-8", errors="replace").splitlines()[-20:])
        raise DemoError(f"`{shlex.join(map(str, cmd))}` exited with status {p.returncode}:\n{tail}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1.0, help="replay speed factor (default 1: the drive's real time)")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "demo", help="results folder")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "demo", help="sim-town demo preset folder")
    ap.add_argument("--install", type=Path, default=REPO / "install", help="colcon install base")
    ap.add_argument("--model", default="", help="model file for the node (default: empty, the package's default model)")
    args = ap.parse_args(argv)

    out, data = args.out.resolve(), args.data.resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    recording = out / "recording"
    score_dir = out / "score"
    py = sys.executable
    biloc = [py, "-c", "import sys; from biloc_core.cli import main; sys.exit(main())"]
    commands: list[tuple[str, float]] = []
    progress = Progress(7)
    node: Child | None = None
    rec: Child | None = None
    t_all = time.monotonic()

    def timed(shown: str, t0: float) -> None:
        commands.append((shown, time.monotonic() - t0))

    try:
        progress.step(f"sim-town demo drives -> {data}")
        t0 = time.monotonic()
        if (data / "splits.yaml").exists():
            timed(f"(data present: {data.relative_to(REPO) if data.is_relative_to(REPO) else data})", t0)
        else:
            run_step(
                [*biloc, "simulate", "--preset", "demo", "--out", data, "--no-progress"],
                logs / "simulate.log",
                progress,
            )
            timed(f"biloc simulate --preset demo --out {data}", t0)
        for name in ("demo", "train_00"):
            if not (data / name).exists():
                raise DemoError(f"{data} holds no {name} bag; remove it to generate the demo preset again")
        train_bags = sorted(str(p) for p in data.glob("train_*") if p.is_dir())
        drive_s = _drive_seconds(data / "splits.yaml", "demo")

        progress.step("colcon build --packages-select biloc_ros")
        t0 = time.monotonic()
        install = args.install.resolve()
        run_step(
            [
                py,
                "-m",
                "colcon",
                "--log-base",
                REPO / "log",
                "build",
                "--base-paths",
                REPO,
                "--packages-select",
                PKG,
                "--build-base",
                REPO / "build",
                "--install-base",
                install,
                "--event-handlers",
                "console_direct-",
            ],
            logs / "colcon.log",
            progress,
        )
        timed("python -m colcon build --packages-select biloc_ros", t0)
        env = ros_env(install)
        lib = install / PKG / "lib" / PKG

        progress.step(f"starting the installed localizer ({args.model or 'the default model'})")
        t0 = time.monotonic()
        node_cmd = [lib / "localizer", "--ros-args", "-p", "use_sim_time:=true"]
        node_cmd += ["-p", f"model:={args.model}"] if args.model else []  # empty: the package's default model
        node = Child("localizer", node_cmd, env, logs / "localizer.log")
        node.wait_for(["active: localizing"], START_TIMEOUT_S, progress)
        timed(shlex.join(["ros2", "run", PKG, "localizer", *map(str, node_cmd[1:])]), t0)

        progress.step("starting record " + " ".join(TOPICS))
        t0 = time.monotonic()
        if recording.exists():
            shutil.rmtree(recording)
        rec = Child("record", [lib / "record", recording, "--topics", *TOPICS], env, logs / "record.log")
        rec.wait_for([f"subscribed {t} " for t in TOPICS], START_TIMEOUT_S, progress)
        timed(f"ros2 run biloc_ros record {recording.name} --topics {' '.join(TOPICS)}", t0)

        progress.step(f"replay --clock {data.name}/demo at rate {args.rate:g}")
        t0 = time.monotonic()
        replay_cmd = [
            lib / "replay",
            data / "demo",
            "--clock",
            "--rate",
            str(args.rate),
            "--topics",
            "/velodyne_points",
            "--wait-for-subscribers",
            "30",
        ]
        player = Child("replay", replay_cmd, env, logs / "replay.log")
        while player.popen.poll() is None:
            if node.popen.poll() is not None:
                player.stop()
                raise DemoError(f"the localizer exited with status {node.popen.returncode} during the replay")
            progress.show(f"of ~{drive_s / args.rate:.0f} s")
            time.sleep(0.5)
        status = player.stop()
        if status != 0:
            raise DemoError(f"replay exited with status {status}:\n{player.tail()}")
        time.sleep(DRAIN_S)
        timed(f"ros2 run biloc_ros replay {data.name}/demo --clock --rate {args.rate:g} --topics /velodyne_points", t0)

        progress.step("stopping; biloc score")
        t0 = time.monotonic()
        rec_status = rec.stop()
        rec = None
        if rec_status != 0:
            raise DemoError(f"record exited with status {rec_status}")
        node_status = node.stop()
        if node_status != 0:
            raise DemoError(f"the localizer exited with status {node_status} on SIGINT")
        node_log = node
        node = None
        score_cmd = [
            *biloc,
            "score",
            "--estimates",
            recording,
            "--truth",
            data / "demo",
            "--out",
            score_dir,
            "--train-bags",
            *train_bags,
        ]
        run_step(score_cmd, logs / "score.log", progress)
        timed(
            f"biloc score --estimates {recording.name} --truth {data.name}/demo --train-bags "
            f"{data.name}/train_0[0-6] --out {score_dir.name}",
            t0,
        )

        progress.step(f"writing {out}")
        from biloc_core.demo_report import write_demo_results

        model = _model_used(node_log)
        summary = write_demo_results(out, score_dir, recording, model, commands)
        progress.done()
    except (DemoError, OSError) as err:
        progress.done()
        print(f"demo: error: {err}", file=sys.stderr)
        if node is not None:
            print(f"--- the localizer's log ({logs / 'localizer.log'}), last lines:", file=sys.stderr)
            print(node.tail(), file=sys.stderr)
        for child in (rec, node):
            if child is not None:
                child.stop()
        return 1
    except KeyboardInterrupt:
        for child in (rec, node):
            if child is not None:
                child.stop()
        return 130
    _print_summary(summary, out, time.monotonic() - t_all)
    return 0


def _model_used(node: Child) -> str:
    """The model file the node loaded, from its configure line (``model PATH: ...``)."""
    for line in node.lines:
        m = re.search(r"\bmodel (\S+\.safetensors): ", line)
        if m:
            return m.group(1)
    raise DemoError("the localizer's log names no model file it loaded")


def _drive_seconds(splits: Path, drive: str) -> float:
    """A drive's length in seconds from splits.yaml (its scans times the preset's scan period)."""
    import yaml

    from biloc_core.sim.presets import get_sim_preset

    doc = yaml.safe_load(splits.read_text(encoding="utf-8"))
    return float(doc["drives"][drive]["scans"]) * get_sim_preset(doc["preset"]).scan_period_s


def _print_summary(summary: dict, out: Path, seconds: float) -> None:
    def row(a: dict) -> str:
        def f(v: object, d: int = 2) -> str:
            return "n/a" if v is None else f"{v:.{d}f}"

        return (
            f"{a['frames']:4d} frames  median {f(a['median_position_m'])} m / {f(a['median_orientation_deg'])} deg  "
            f"p90 {f(a['p90_position_m'])} m  in 2 sigma {f(a['coverage_2sigma'], 3)}"
        )

    lat = summary["latency_ms"]
    print(f"covered (>= 4 training passes): {row(summary['covered'])}")
    print(f"all frames:                     {row(summary['all'])}")
    print(f"latency receive -> publish: p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms  ({summary['cpu']})")
    print(f"model: {summary['model']}")
    print(f"report: {out / 'report.md'}  (summary.json, trajectory.png, error_cdf.png; {seconds:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
