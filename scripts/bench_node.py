"""Node latency benchmark: the ``localizer`` node's receive -> publish latency beside the pipeline alone, and its
behaviour at twice the rate it sustains. Prints a Markdown table and writes it (with the raw numbers) to
``docs/results/node_latency.json`` and the "Node latency" section of docs/BENCHMARKS.md is copied from the printout.

Run from the repository root (about 5 minutes on 2 cores):

    .venv/bin/python scripts/bench_node.py [--scans 24] [--overload-scans 60] [--out docs/results/node_latency.json]

What it does, on ONE core for the node (``taskset`` core 0, ``threads: 1``; the publishing client runs on core 1):

- models: the shipped-scale BiLoc deploy model (``biloc-t``, docs/results/standard/models/biloc_s0.deploy.safetensors)
  and a paper-scale one (preset ``biloc``, random weights: latency does not depend on the values; written as a deploy
  file with the shipped model's metadata), each at K = 1 and K = 8;
- clouds: sim-town tiny's test drive at the model's 0.4 s scan period (HDL-32E layout, decimated to 512 firings);
- pipeline alone: CDR -> ``OnlineLocalizer.push`` on the same clouds in a fresh process on core 0, before the node,
  with the same 50 ms idle gap before each scan as the node's paced run;
- node: the clouds published one at a time (the next after the previous pose arrived), so nothing queues: the node's
  own receive -> publish latency (its /diagnostics, steady clock) and the client's publish -> pose received;
- overload (paper scale, K = 8): the clouds published at twice the rate the paced run sustained; the counters
  (received = localized + dropped by cause) and the queue wait (receive -> processing start) per diagnostics report,
  whose trend (least-squares slope) shows whether latency grows.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from biloc_core.platform_info import cpu_name

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
SHIPPED = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
PACE_S = 0.05  # paced runs: a scan goes out at least this long after the previous one and after its pose


def paper_scale_model(path: Path) -> Path:
    """A deploy file of the paper-scale ``biloc`` preset with random weights and the shipped model's metadata."""
    import torch

    from biloc_core.deploy import export_deploy
    from biloc_core.inference import load_localizer
    from biloc_core.models.registry import build_model, get_config

    _, info = load_localizer(SHIPPED)
    torch.manual_seed(0)
    model = build_model(get_config("biloc")).eval()
    model.pose_stats = info.pose_stats
    export_deploy(model, dataclasses.replace(info, model=get_config("biloc")), path)
    return path


def pipeline_alone(model: Path, k: int, clouds: list[bytes], work: Path) -> dict[str, float]:
    """p50 / p99 ms of ``OnlineLocalizer.push`` (projection + encode + decode) per scan, in a fresh process on core 0
    (the node's conditions: ``taskset -c 0``, threads 1), the first push left out (one-off costs)."""
    np.savez(work / "clouds.npz", *[np.frombuffer(c, np.uint8) for c in clouds])
    cmd = ["taskset", "-c", "0", sys.executable, __file__, "--pipeline-only", str(model), str(k), str(work)]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _pipeline_only(model: str, k: int, work: Path) -> None:
    from biloc_core.inference import Estimate, LocalizerSettings, OnlineLocalizer
    from biloc_ros.cloud_input import decode_points, read_header

    with np.load(work / "clouds.npz", allow_pickle=False) as z:
        clouds = [z[f"arr_{i}"].tobytes() for i in range(len(z.files))]
    loc = OnlineLocalizer.from_file(model, LocalizerSettings(hypotheses=k, threads=1))
    times, cpu = [], []
    for raw in clouds:
        time.sleep(PACE_S)  # paced as the node's clouds are: the same idle gaps between scans
        t0, c0 = time.perf_counter(), time.thread_time()
        h = read_header(raw)
        out = loc.push(decode_points(h, 10**8), h.stamp_ns)
        times.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
        assert isinstance(out, Estimate), out
    a, c = np.asarray(times[1:]), np.asarray(cpu[1:])
    res = {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "n": int(a.size)}
    res.update({"cpu_p50_ms": float(np.percentile(c, 50)), "cpu_p99_ms": float(np.percentile(c, 99))})
    print(json.dumps(res))


class NodeRun:
    """One node process on core 0 and this process's client (core 1)."""

    def __init__(self, client, model: Path, k: int, ns: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from ros_harness import Proc
        from sensor_msgs.msg import PointCloud2

        self.client, self.ns = client, ns
        self.poses = client.collect(f"{ns}/pose", PoseWithCovarianceStamped)
        self.diag = client.collect("/diagnostics", DiagnosticArray)
        self.pub = client.publisher(f"{ns}/velodyne_points", PointCloud2, client.qos(depth=100))
        args = ["-p", f"model:={model}", "-p", f"hypotheses:={k}", "-p", "threads:=1", "-p", "max_scan_age_s:=0.0"]
        args += ["-p", "diagnostics_period_s:=0.5", "-r", f"__ns:={ns}"]
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        cmd = ["taskset", "-c", "0", sys.executable, "-m", "biloc_ros.localizer", "--ros-args", *args]
        self.proc = Proc(cmd, env)
        self.proc.wait_for("active: localizing", timeout=180)
        client.wait_for_subscribers(self.pub)

    def reports(self) -> list[dict[str, str]]:
        name = f"{self.ns}/biloc_localizer: localization"
        return [{kv.key: kv.value for kv in st.values} for _, a in self.diag for st in a.status if st.name == name]

    def wait_settled(self) -> dict[str, str]:
        """The node's report once its counters settle: two reports after this call with nothing in flight and the
        same received count (a burst may lose clouds before the node's subscription: received <= published)."""
        start = len(self.reports())

        def done():
            r = self.reports()[start:]
            settled = len(r) >= 2 and r[-1]["scans in flight"] == "0"
            return r[-1] if settled and r[-1]["scans received"] == r[-2]["scans received"] else None

        return self.client.spin_until(done, 300, "the node's counters to settle")

    def stop(self) -> int:
        return self.proc.stop(signal.SIGINT)


def paced(run: NodeRun, clouds: list[bytes]) -> dict[str, float]:
    """Publish one cloud at a time; the node's latency percentiles and the client's publish -> pose."""
    client_ms = []
    for i, raw in enumerate(clouds):
        t0 = time.monotonic()
        run.pub.publish(raw)
        run.client.spin_until(lambda i=i: len(run.poses) > i, 300, f"pose {i}")
        client_ms.append((run.poses[i][0] - t0) * 1e3)
        run.client.spin_until(lambda t0=t0: time.monotonic() - t0 >= PACE_S, 5)  # PACE_S apart at least
    rep = run.wait_settled()
    c = np.asarray(client_ms[1:])
    return {
        "node_p50_ms": float(rep["latency p50 (ms)"]),
        "node_p99_ms": float(rep["latency p99 (ms)"]),
        "node_cpu_p50_ms": float(rep["processing cpu p50 (ms)"]),
        "node_cpu_p99_ms": float(rep["processing cpu p99 (ms)"]),
        "client_p50_ms": float(np.percentile(c, 50)),
        "client_p99_ms": float(np.percentile(c, 99)),
        "localized": int(rep["scans localized"]),
    }


def overload(run: NodeRun, clouds: list[bytes], period_s: float) -> dict:
    """Publish every ``period_s`` (half the sustained processing time); counters and the queue-wait trend."""
    t_start = time.monotonic()
    for i, raw in enumerate(clouds):
        run.client.spin_until(lambda i=i: time.monotonic() >= t_start + i * period_s, 60)
        run.pub.publish(raw)
    rep = run.wait_settled()
    name = f"{run.ns}/biloc_localizer: localization"
    arrivals = [t for t, a in run.diag if any(st.name == name for st in a.status) and t >= t_start]
    gaps = np.diff(arrivals) if len(arrivals) > 1 else np.array([float("nan")])
    series = [(float(r["queue wait max (ms)"]), float(r["queue wait p50 (ms)"])) for r in run.reports()]
    series = [s for s in series if np.isfinite(s[0])]
    mx = np.asarray([s[0] for s in series])
    slope = float(np.polyfit(np.arange(mx.size) * 0.5, mx, 1)[0]) if mx.size >= 3 else float("nan")
    dropped = {k[len("dropped ") :]: int(v) for k, v in rep.items() if k.startswith("dropped ") and int(v)}
    half = mx.size // 2
    return {
        "publish_period_ms": period_s * 1e3,
        "published": len(clouds),
        "received": int(rep["scans received"]),
        "localized": int(rep["scans localized"]),
        "dropped": dropped,
        "adds_up": int(rep["scans received"]) == int(rep["scans localized"]) + sum(dropped.values()),
        "queue_wait_max_ms_first_half_median": float(np.median(mx[:half])) if half else float("nan"),
        "queue_wait_max_ms_second_half_median": float(np.median(mx[half:])) if half else float("nan"),
        "queue_wait_max_slope_ms_per_s": slope,
        "latency_p50_ms": float(rep["latency p50 (ms)"]),
        "latency_p99_ms": float(rep["latency p99 (ms)"]),
        "diagnostics_max_gap_s": float(np.max(gaps)),  # 0.5 s period: the executor is not blocked by the worker
    }


def markdown(res: dict) -> str:
    lines = [
        f"CPU: {res['cpu']} (kernel path {res['kernel_path']}); node on one core (taskset core 0, threads 1), "
        f"client on core 1; sim-town tiny clouds ({res['points_per_cloud']} points), {res['scans']} scans per row "
        f"(the first left out), published one at a time; 1-min load average {res['load_average_at_start']:.1f} at "
        f"the start, {res['load_average_at_end']:.1f} at the end (a shared machine: wall times include waiting for "
        "the core; the CPU-time column does not). Receive -> publish is the node's own /diagnostics figure "
        "(steady clock; the first scan after configure, which pays one-off costs, left out); publish -> pose is the "
        "client's; the pipeline alone is CDR decode + OnlineLocalizer.push in a fresh process on the same core, "
        "same clouds, same run (its first push left out).",
        "",
        "| model | K | pipeline alone p50 / p99 (ms) | node receive -> publish p50 / p99 (ms) | client publish -> pose "
        "p50 / p99 (ms) | node / pipeline (p50) | CPU per scan, pipeline / node worker p50 (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in res["rows"]:
        p, n = row["pipeline"], row["node"]
        lines.append(
            f"| {row['model']} | {row['k']} | {p['p50_ms']:.1f} / {p['p99_ms']:.1f} | {n['node_p50_ms']:.1f} / "
            f"{n['node_p99_ms']:.1f} | {n['client_p50_ms']:.1f} / {n['client_p99_ms']:.1f} | "
            f"{n['node_p50_ms'] / p['p50_ms']:.2f}x | {p['cpu_p50_ms']:.1f} / {n['node_cpu_p50_ms']:.1f} |"
        )
    o = res["overload"]
    lines += [
        "",
        f"Overload ({o['model']}, K = {o['k']}): {o['published']} clouds published every "
        f"{o['publish_period_ms']:.0f} ms "
        f"(half the paced receive -> publish p50), {o['received']} received by the node: localized "
        f"{o['localized']}, dropped {o['dropped']} "
        f"(received = localized + dropped: {o['adds_up']}); queue wait (receive -> processing start) per 0.5 s report: "
        f"median of the maxima {o['queue_wait_max_ms_first_half_median']:.0f} ms in the first half, "
        f"{o['queue_wait_max_ms_second_half_median']:.0f} ms in the second, slope "
        f"{o['queue_wait_max_slope_ms_per_s']:+.1f} ms/s; receive -> publish p50 / p99 "
        f"{o['latency_p50_ms']:.0f} / {o['latency_p99_ms']:.0f} ms; the 0.5 s diagnostics kept coming (largest gap "
        f"between two reports {o['diagnostics_max_gap_s']:.2f} s: the executor is not blocked by the worker).",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=24, help="scans per latency row (default 24)")
    ap.add_argument("--overload-scans", type=int, default=60, help="scans of the overload run (default 60)")
    ap.add_argument("--out", type=Path, default=REPO / "docs/results/node_latency.json")
    ap.add_argument("--pipeline-only", nargs=3, metavar=("MODEL", "K", "DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pipeline_only:
        _pipeline_only(args.pipeline_only[0], int(args.pipeline_only[1]), Path(args.pipeline_only[2]))
        return 0

    import ros_harness
    from localizer_harness import PERIOD_NS, make_drive, restamp

    from biloc_core import kernels

    ros_harness.configure_dds_env()
    tmp = Path(tempfile.mkdtemp(prefix="bench-node-"))
    n_drive = max(args.scans, 12)
    drive = make_drive(tmp, n=n_drive)
    paper = paper_scale_model(tmp / "biloc_paper_random.deploy.safetensors")
    client = ros_harness.RosClient("bench_node_client")
    os.sched_setaffinity(0, {1 % (os.cpu_count() or 1)})
    from biloc_core.bags.messages import POINTCLOUD2, typestore

    points = int(typestore().deserialize_cdr(drive.clouds[0], POINTCLOUD2).width)
    res: dict = {
        "load_average_at_start": os.getloadavg()[0],
        "cpu": cpu_name(),
        "kernel_path": kernels.resolve_path(None),
        "scans": args.scans,
        "points_per_cloud": points,
        "rows": [],
    }
    run_id = 0
    for name, model in (("biloc-t (shipped)", SHIPPED), ("biloc (paper scale, random)", paper)):
        for k in (1, 8):
            t0 = time.time_ns()
            clouds = [restamp(drive.clouds[i % n_drive], t0 + i * PERIOD_NS) for i in range(args.scans)]
            pipe = pipeline_alone(model, k, clouds, tmp)
            run = NodeRun(client, model, k, f"/bench{run_id}")
            run_id += 1
            node = paced(run, [restamp(c, t0 + 10**12 + i * PERIOD_NS) for i, c in enumerate(clouds)])
            assert run.stop() == 0, run.proc.tail()
            res["rows"].append({"model": name, "k": k, "pipeline": pipe, "node": node})
            print(f"{name} K={k}: pipeline {pipe}, node {node}", flush=True)
    sustained = res["rows"][-1]["node"]["node_p50_ms"] * 1e-3
    run = NodeRun(client, paper, 8, f"/bench{run_id}")
    t0 = time.time_ns()
    clouds = [restamp(drive.clouds[i % n_drive], t0 + i * PERIOD_NS) for i in range(args.overload_scans)]
    res["overload"] = {"model": "biloc (paper scale, random)", "k": 8, **overload(run, clouds, sustained / 2)}
    assert run.stop() == 0, run.proc.tail()
    client.close()
    res["load_average_at_end"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    text = markdown(res)
    print(text)
    args.out.write_text(json.dumps({**res, "markdown": text}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
