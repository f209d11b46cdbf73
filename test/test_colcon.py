"""The package builds with colcon as a genuine ament_python package (the session's ``ros_prefix`` build), and its
executables resolve the way ``ros2 run biloc_ros <exe>`` resolves them: the package prefix from the ament index on
AMENT_PREFIX_PATH, then ``<prefix>/lib/biloc_ros/<exe>``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from ros_harness import site_packages

from conftest import REPO


def test_colcon_install_layout(ros_prefix) -> None:
    prefix_dir = ros_prefix.prefix
    site = site_packages(prefix_dir)
    assert (site / "biloc_core" / "projection.py").is_file() and (site / "biloc_ros" / "__init__.py").is_file()
    assert (prefix_dir / "share" / "biloc_ros" / "package.xml").is_file()
    assert (prefix_dir / "share" / "ament_index" / "resource_index" / "packages" / "biloc_ros").is_file()
    configs = sorted((REPO / "config").glob("*.yaml")) + sorted((REPO / "config").glob("*.xml"))
    assert any(c.name == "fastdds_shm.xml" for c in configs)
    for cfg in configs:
        installed = prefix_dir / "share" / "biloc_ros" / "config" / cfg.name
        assert installed.read_bytes() == cfg.read_bytes()
    # nothing lands in bin/: ros2 run looks in lib/<pkg> only
    assert not (prefix_dir / "bin").exists() or not any((prefix_dir / "bin").iterdir())


def test_ros2_run_resolution_and_installed_copy_runs(ros_prefix) -> None:
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = ros_prefix.env["AMENT_PREFIX_PATH"]
    try:
        prefix = Path(get_package_prefix("biloc_ros"))
        share = Path(get_package_share_directory("biloc_ros"))
    finally:
        if old is None:
            os.environ.pop("AMENT_PREFIX_PATH")
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    assert prefix == ros_prefix.prefix and share == ros_prefix.share()
    for name in ("biloc", "replay", "record"):
        exe = ros_prefix.executable(name)
        assert exe == prefix / "lib" / "biloc_ros" / name and os.access(exe, os.X_OK)
        shebang = exe.read_text().splitlines()[0]
        assert shebang.startswith("#!") and Path(shebang[2:].split()[0]).resolve() == Path(sys.executable).resolve()
    env = ros_prefix.env
    biloc = ros_prefix.executable("biloc")
    out = subprocess.run([biloc, "--help"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "info" in out.stdout and "examples:" in out.stdout
    ver = subprocess.run([biloc, "--version"], env=env, capture_output=True, text=True, timeout=120)
    assert str(site_packages(ros_prefix.prefix)) in ver.stdout  # the installed copy runs, not the source tree
    for name in ("replay", "record"):
        exe = ros_prefix.executable(name)
        usage = subprocess.run([exe, "--help"], env=env, capture_output=True, text=True, timeout=120)
        assert usage.returncode == 0 and f"usage: {name}" in usage.stdout, usage.stderr
