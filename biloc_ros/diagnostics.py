"""The localizer node's counters, latency statistics and its /diagnostics message; per-cause warning throttling.

Counters add up at every instant: ``received = localized + sum(dropped) + in_flight``, where ``dropped`` is keyed by
:class:`~biloc_core.inference.DropReason` value (the pipeline's reasons and the node's: malformed, wrong_frame,
stale, overload, inactive, superseded) and ``in_flight`` counts scans queued for or inside the worker. Malformed scans
are also counted by defect (:data:`biloc_ros.cloud_input.DEFECTS`).

Times: ``latency`` = receive (the subscription callback) -> the pose published, on the steady clock (the first
localized scan after configure is reported on its own, ``first scan latency``: it pays one-off costs such as
rosbags generating its deserializer and the kernels' first calls);
``processing cpu`` = the worker thread's CPU time per localized scan (decode of the message to the pose published:
less sensitive than wall time to other processes on the core); ``input_delay`` = the node's clock at receive minus
the header stamp (sim time under ``use_sim_time``);
``queue wait`` = receive -> the worker starting on the scan (steady clock: the age the node adds before it works on a
scan, independent of how the clouds are stamped), reported per diagnostics period so that a growing trend under
overload shows.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from biloc_core.inference import DropReason

LATENCY_SAMPLES = 1000  # rolling window of the latency percentiles
OK, WARN, ERROR = 0, 1, 2
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}


@dataclass(frozen=True)
class Status:
    level: int
    message: str


class NodeStats:
    """Thread-safe counters and timings of one node (the callback, the worker and the timer all write or read)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.received = 0
            self.localized = 0
            self.in_flight = 0
            self.dropped: Counter[str] = Counter()
            self.malformed: Counter[str] = Counter()
            self.ambiguous = 0
            self.latency_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
            self.input_delay_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
            self.cpu_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
            self._start_age_ms: list[float] = []
            self.last_spread_m = float("nan")
            self.last_outcome = ""
            self.first_latency_ms = float("nan")

    # --- writers ---------------------------------------------------------------------------------------------
    def on_receive(self, queued: bool) -> None:
        with self._lock:
            self.received += 1
            if queued:
                self.in_flight += 1

    def on_drop(self, reason: DropReason | str, was_in_flight: bool = True, defect: str = "") -> None:
        key = reason.value if isinstance(reason, DropReason) else str(reason)
        with self._lock:
            self.dropped[key] += 1
            if defect:
                self.malformed[defect] += 1
            if was_in_flight:
                self.in_flight -= 1
            self.last_outcome = key

    def on_start(self, queue_wait_ms: float, input_delay_ms: float) -> None:
        with self._lock:
            self._start_age_ms.append(queue_wait_ms)
            self.input_delay_ms.append(input_delay_ms)

    def on_localized(self, latency_ms: float, spread_m: float, ambiguous: bool, cpu_ms: float = float("nan")) -> None:
        with self._lock:
            self.localized += 1
            self.in_flight -= 1
            if self.localized == 1:
                self.first_latency_ms = latency_ms
            else:
                self.latency_ms.append(latency_ms)
                self.cpu_ms.append(cpu_ms)
            self.last_spread_m = spread_m
            self.ambiguous += int(ambiguous)
            self.last_outcome = "ambiguous" if ambiguous else "localized"

    # --- the report --------------------------------------------------------------------------------------------
    def snapshot(self) -> dict[str, str]:
        """Key -> value strings for the DiagnosticStatus (queue waits: those since the previous snapshot)."""
        with self._lock:
            ages, self._start_age_ms = self._start_age_ms, []
            out = {
                "scans received": str(self.received),
                "scans localized": str(self.localized),
                "scans in flight": str(self.in_flight),
                "scans dropped": str(sum(self.dropped.values())),
                "ambiguous estimates": str(self.ambiguous),
            }
            for r in DropReason:
                out[f"dropped {r.value}"] = str(self.dropped.get(r.value, 0))
            for k, v in sorted(self.dropped.items()):
                out.setdefault(f"dropped {k}", str(v))  # causes outside DropReason (internal_error)
            for k, v in sorted(self.malformed.items()):
                out[f"malformed {k}"] = str(v)
            out.update(_percentiles("latency", self.latency_ms))
            out.update(_percentiles("processing cpu", self.cpu_ms))
            out["first scan latency (ms)"] = _fmt(self.first_latency_ms)
            out.update(_percentiles("input delay", self.input_delay_ms))
            out["queue wait p50 (ms)"] = _fmt(np.percentile(ages, 50)) if ages else "nan"
            out["queue wait max (ms)"] = _fmt(max(ages)) if ages else "nan"
            out["queue wait samples"] = str(len(ages))
            out["hypothesis spread (m)"] = _fmt(self.last_spread_m, 3)
            out["last outcome"] = self.last_outcome
        return out


def _fmt(v: float, digits: int = 2) -> str:
    return f"{float(v):.{digits}f}"


def _percentiles(name: str, values: deque[float]) -> dict[str, str]:
    if not values:
        return {f"{name} p50 (ms)": "nan", f"{name} p99 (ms)": "nan"}
    a = np.asarray(values)
    return {f"{name} p50 (ms)": _fmt(np.percentile(a, 50)), f"{name} p99 (ms)": _fmt(np.percentile(a, 99))}


def diagnostic_array(stamp_msg: object, name: str, hardware_id: str, status: Status, values: dict[str, str]) -> object:
    """diagnostic_msgs/DiagnosticArray with one status."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    st = DiagnosticStatus()
    st.level = bytes([status.level])
    st.name = name
    st.message = status.message
    st.hardware_id = hardware_id
    st.values = [KeyValue(key=k, value=v) for k, v in values.items()]
    arr = DiagnosticArray()
    arr.header.stamp = stamp_msg
    arr.status = [st]
    return arr


class WarnThrottle:
    """At most one message per key every ``period_s`` seconds (steady clock); the next one says how many were held
    back. rclpy's own throttling is keyed by call site, so all causes logged from one line would share one throttle."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._held: Counter[str] = Counter()
        self._lock = threading.Lock()

    def __call__(self, key: str, message: str) -> str | None:
        """The message to log now (with the held-back count), or None to hold it back."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._held[key] += 1
                return None
            self._last[key] = now
            held = self._held.pop(key, 0)
        return message + (f" ({held} more since the last such warning)" if held else "")
