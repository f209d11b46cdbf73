"""Rewrite the build-container paths baked into the ROS wheels' CMake exports so that an interface package can be
built against the venv (ros-pip-facts section 2, workaround 3).

The Jazzy message wheels ship ``share/<pkg>/cmake/export_<pkg>__rosidl_generator_pyExport.cmake`` files whose imported
targets name ``/opt/python/cp3XX-cp3XX/include/python3.XX`` and that build's NumPy include directory; CMake refuses
targets with non-existent include paths. This replaces them with this interpreter's include directory and this
NumPy's. Idempotent; prints how many files it changed. Usage: ``python scripts/fix_ros_wheel_cmake_paths.py [PREFIX]``
(PREFIX defaults to ``sys.prefix``, the venv).
"""

from __future__ import annotations

import re
import sys
import sysconfig
from pathlib import Path

_PYINC = re.compile(r"/opt/python/cp3\d+-cp3\d+/include/python3\.\d+")
_NPINC = re.compile(r"/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/_core/include")


def fix(prefix: Path) -> int:
    """Rewrite every ``prefix/share/*/cmake/*.cmake`` naming /opt/python; return the number of files changed."""
    import numpy

    pyinc, npinc = sysconfig.get_paths()["include"], numpy.get_include()
    changed = 0
    for path in sorted(prefix.glob("share/*/cmake/*.cmake")):
        text = path.read_text()
        if "/opt/python/" not in text:
            continue
        new = _PYINC.sub(lambda _m: pyinc, _NPINC.sub(lambda _m: npinc, text))
        if new != text:
            path.write_text(new)
            changed += 1
    return changed


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(sys.prefix)
    print(f"fix_ros_wheel_cmake_paths: {fix(root)} file(s) rewritten under {root}")
