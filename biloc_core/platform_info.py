"""What machine a figure was measured on: the one CPU-name helper of benchmarks, reports and tests."""

from __future__ import annotations

import platform


def cpu_name() -> str:
    """The CPU's model name (what lscpu prints as "Model name", read from /proc/cpuinfo), else
    :func:`platform.processor` (or the machine type) where there is no /proc/cpuinfo."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
