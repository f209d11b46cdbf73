"""ament_python package biloc_ros: installs the ROS-free core ``biloc_core`` and the rclpy layer ``biloc_ros``."""

from __future__ import annotations

from glob import glob

from setuptools import Extension, find_packages, setup

PACKAGE = "biloc_ros"

# Single-pass range-image projection; biloc_core/projection.py holds its NumPy reference and falls back to it.
PROJECTION = Extension(
    "biloc_core._projection", ["biloc_core/_projection.c"], extra_compile_args=["-O3", "-std=c99"], libraries=["m"]
)

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["biloc_core", "biloc_core.*", "biloc_ros", "biloc_ros.*"]),
    package_data={"biloc_core": ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
    ],
    python_requires=">=3.10",
    ext_modules=[PROJECTION],
    zip_safe=False,
    maintainer="BiLoc-ROS developers",
    maintainer_email="biloc-ros@example.org",
    description="1-bit vision-transformer LiDAR global localization for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "biloc = biloc_core.cli:main",
        ],
    },
)
