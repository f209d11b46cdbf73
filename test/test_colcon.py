"""The package builds with colcon as a genuine ament_python package, and its executables resolve the way
``ros2 run biloc_ros <exe>`` resolves them: the package prefix from the ament index on AMENT_PREFIX_PATH, then
``<prefix>/lib/biloc_ros/<exe>``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import REPO


def test_colcon_build_and_ros2_run_resolution(tmp_path: Path) -> None:
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "colcon",
            "--log-base",
            str(tmp_path / "log"),
            "build",
            "--base-paths",
            str(REPO),
            "--build-base",
            str(tmp_path / "build"),
            "--install-base",
            str(tmp_path / "install"),
            "--packages-select",
            "biloc_ros",
            "--event-handlers",
            "console_direct-",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    prefix_dir = tmp_path / "install" / "biloc_ros"
    site = prefix_dir / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    assert (site / "biloc_core" / "projection.py").is_file() and (site / "biloc_ros" / "__init__.py").is_file()
    assert (prefix_dir / "share" / "biloc_ros" / "package.xml").is_file()
    assert (prefix_dir / "share" / "ament_index" / "resource_index" / "packages" / "biloc_ros").is_file()
    for cfg in sorted((REPO / "config").glob("*.yaml")):
        assert (prefix_dir / "share" / "biloc_ros" / "config" / cfg.name).is_file()

    # what `source install/setup.bash` provides
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix_dir), PYTHONPATH=str(site))
    from ament_index_python.packages import get_package_prefix

    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = str(prefix_dir)
    try:
        prefix = Path(get_package_prefix("biloc_ros"))
    finally:
        if old is None:
            os.environ.pop("AMENT_PREFIX_PATH")
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    assert prefix == prefix_dir
    exe = prefix / "lib" / "biloc_ros" / "biloc"
    assert exe.is_file() and os.access(exe, os.X_OK)
    shebang = exe.read_text().splitlines()[0]
    assert shebang.startswith("#!") and Path(shebang[2:].split()[0]).resolve() == Path(sys.executable).resolve()
    out = subprocess.run([str(exe), "--help"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "info" in out.stdout and "examples:" in out.stdout
    ver = subprocess.run([str(exe), "--version"], env=env, capture_output=True, text=True, timeout=120)
    assert str(site) in ver.stdout  # the installed copy runs, not the source tree
