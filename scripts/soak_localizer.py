"""Soak benchmark of the installed localizer (issue 20; not a CI test): ``replay --loop --clock`` of a sim-town drive
into the node (``use_sim_time``) for a fixed wall time at ~1.2x the rate the node sustains, recording from
/diagnostics the latency p50 / p99 (receive -> publish; the node's rolling window of its last 1000 localized scans),
the drops by cause and the queue wait (receive -> processing start, the maximum since the previous report), and the
node process's RSS from /proc, once a second (the node's diagnostics period).

    nice -n 5 python scripts/soak_localizer.py --minutes 10 --out docs/results/soak --plot docs/soak.png

Steps: colcon-build the package into a temporary prefix and start the executables as ``ros2 run`` resolves them
(test/ros_harness.py, the tests' harness); generate sim-town ``tiny``'s test_00 at sweep_stride 4 (0.4 s, the model's
scan period); calibrate: one pass at rate 2 (a scan every 0.2 s) gives the node's latency p50, and the rate it
sustains is taken as 1 / p50 scans per second; soak at ``--factor`` (1.2) times that; write ``soak.json`` (every
sample, the settings, the CPU) and the plot. The model defaults to the committed standard deploy model at K = 64:
at K = 8 the node (~8 ms per tiny-preset scan here) outpaces what ``replay`` delivers (~56 clouds/s in a trial).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from biloc_core.platform_info import cpu_name

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))  # the tests' ROS harness: the same build and process handling
DEFAULT_MODEL = REPO / "docs/results/standard/models/biloc_s0.deploy.safetensors"
NODE = "/biloc_localizer"
PERIOD_S = 0.4


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class Reports:
    """The node's /diagnostics status values, as they arrive."""

    def __init__(self, client) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.values: list[dict[str, str]] = []
        self.level: list[int] = []
        name = f"{NODE}: localization"

        def on(arr) -> None:
            for st in arr.status:
                if st.name == name:
                    self.values.append({kv.key: kv.value for kv in st.values})
                    self.level.append(st.level[0] if isinstance(st.level, bytes) else int(st.level))

        client.node.create_subscription(DiagnosticArray, "/diagnostics", on, client.qos(depth=100))


def start_node(prefix, model: Path, k: int):
    from ros_harness import Proc

    args = ["-p", f"model:={model}", "-p", f"hypotheses:={k}", "-p", "use_sim_time:=true"]
    node = Proc([prefix.executable("localizer"), "--ros-args", *args], prefix.env)
    node.wait_for(r"active: localizing clouds on /velodyne_points", timeout=120)
    return node


def replay(prefix, bag: Path, *args: str):
    from ros_harness import Proc

    cmd = [prefix.executable("replay"), bag, "--clock", "--topics", "/velodyne_points", "--wait-for-subscribers", "30"]
    return Proc([*cmd, *args], prefix.env)


def calibrate(prefix, client, bag: Path, model: Path, k: int, rate: float) -> dict:
    """One pass at ``rate`` (slow enough that nothing queues, fast enough to keep the caches warm): the node's
    latency p50 and p99."""
    reports = Reports(client)
    node = start_node(prefix, model, k)
    try:
        with replay(prefix, bag, "--rate", f"{rate:g}") as rp:
            client.spin_until(lambda: rp.popen.poll() is not None, timeout=600, what="the calibration pass")
        client.spin_until(
            lambda: reports.values and reports.values[-1]["scans in flight"] == "0", timeout=60, what="settled"
        )
        client.spin_until(lambda: len(reports.values) >= 2, timeout=10)
        last = reports.values[-1]
    finally:
        node.stop(signal.SIGINT)
    return {
        "latency_p50_ms": float(last["latency p50 (ms)"]),
        "latency_p99_ms": float(last["latency p99 (ms)"]),
        "scans": int(last["scans received"]),
        "localized": int(last["scans localized"]),
    }


def soak(prefix, client, bag: Path, model: Path, k: int, rate: float, seconds: float) -> dict:
    reports = Reports(client)
    node = start_node(prefix, model, k)
    samples = []
    t0 = time.monotonic()
    try:
        with replay(prefix, bag, "--loop", "--rate", f"{rate:.4f}") as rp:
            seen = 0
            while time.monotonic() - t0 < seconds:
                client.executor.spin_once(timeout_sec=0.05)
                if len(reports.values) > seen:
                    seen = len(reports.values)
                    samples.append(
                        {
                            "t_s": time.monotonic() - t0,
                            "rss_mb": rss_mb(node.popen.pid),
                            "level": reports.level[-1],
                            **reports.values[-1],
                        }
                    )
                if rp.popen.poll() is not None:
                    raise RuntimeError(f"replay ended early:\n{rp.tail()}")
            rp.stop(signal.SIGINT)
        client.spin_for_quiet(lambda: len(reports.values), quiet_s=0.1, timeout=3)
        final = reports.values[-1]
    finally:
        code = node.stop(signal.SIGINT)
    return {"samples": samples, "final": final, "node_exit": code, "traceback": "Traceback" in node.output}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = result["soak"]["samples"]
    t = [x["t_s"] / 60 for x in s]
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(t, [float(x["latency p50 (ms)"]) for x in s], label="latency p50 (receive -> publish)")
    ax[0].plot(t, [float(x["latency p99 (ms)"]) for x in s], label="latency p99")
    ax[0].plot(t, [float(x["queue wait max (ms)"]) for x in s], label="queue wait max (per report)", lw=0.7)
    ax[0].set_ylabel("ms")
    ax[0].legend(fontsize=8)
    received = [int(x["scans received"]) for x in s]
    ax[1].plot(t, received, label="received", color="k")
    ax[1].plot(t, [int(x["scans localized"]) for x in s], label="localized")
    for cause in ("superseded", "overload", "window_incomplete", "stale"):
        ax[1].plot(t, [int(x[f"dropped {cause}"]) for x in s], label=f"dropped {cause}")
    ax[1].set_ylabel("scans (cumulative)")
    ax[1].legend(fontsize=8)
    ax[2].plot(t, [x["rss_mb"] for x in s])
    ax[2].set_ylabel("node RSS (MB)")
    ax[2].set_xlabel("minutes")
    fig.suptitle(
        f"localizer soak: replay --loop at {result['rate']:.2f}x ({result['scans_per_s']:.2f} scans/s), "
        f"K = {result['k']}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--factor", type=float, default=1.2, help="soak rate / the rate the node sustains")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    p.add_argument("-k", type=int, default=64, help="hypotheses (default 64: at K = 8 the node outpaces replay here)")
    p.add_argument("--calibration-rate", type=float, default=2.0, help="replay rate of the calibration pass")
    p.add_argument("--scans", type=int, default=60, help="at most this many scans of the drive (one loop)")
    p.add_argument("--out", type=Path, required=True, help="folder for soak.json")
    p.add_argument("--plot", type=Path, required=True, help="PNG to write")
    args = p.parse_args()

    from ros_harness import RosClient, build_package, configure_dds_env, loopback_shm_profile

    from biloc_core.bags.messages import POINTCLOUD2
    from biloc_core.bags.reader import iter_messages, open_bag
    from biloc_core.sim.generate import generate
    from biloc_core.sim.presets import get_sim_preset

    work = Path(tempfile.mkdtemp(prefix="biloc_soak_"))
    os.environ.setdefault("BILOC_TEST_DOMAIN_ID", "49")
    configure_dds_env(loopback_shm_profile(work / "dds"))
    prefix = build_package(work / "colcon")
    preset = dataclasses.replace(get_sim_preset("tiny"), sweep_stride=4)
    generate(preset, work / "sim", drives=["test_00"], max_scans=args.scans)
    bag = work / "sim" / "test_00"
    with open_bag(bag) as reader:
        n_scans = sum(1 for _ in iter_messages(reader, "/velodyne_points", (POINTCLOUD2,)))
    client = RosClient("biloc_soak")
    try:
        cal = calibrate(prefix, client, bag, args.model, args.k, args.calibration_rate)
        sustained = 1000.0 / cal["latency_p50_ms"]  # scans/s
        rate = args.factor * sustained * PERIOD_S
        print(f"calibration: {cal}; sustained ~{sustained:.2f} scans/s; soak at rate {rate:.3f}", flush=True)
        res = soak(prefix, client, bag, args.model, args.k, rate, args.minutes * 60)
    finally:
        client.close()
    result = {
        "command": " ".join(sys.argv),
        "cpu": cpu_name(),
        "kernel_path": res["final"].get("kernel path", ""),
        "model": str(args.model.relative_to(REPO) if args.model.is_relative_to(REPO) else args.model),
        "k": args.k,
        "drive": f"sim-town tiny test_00, sweep_stride 4, {n_scans} scans per loop (--scans {args.scans})",
        "calibration": {"rate": args.calibration_rate, **cal},
        "sustained_scans_per_s": sustained,
        "rate": rate,
        "scans_per_s": rate / PERIOD_S,
        "soak": res,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "load_average_at_end": os.getloadavg(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.json").write_text(json.dumps(result, indent=1))
    plot(result, args.plot)
    f = res["final"]
    print(json.dumps({k: v for k, v in f.items()}, indent=1))
    return 0 if res["node_exit"] == 0 and not res["traceback"] else 1


if __name__ == "__main__":
    sys.exit(main())
