"""ament_python package biloc_ros: installs the ROS-free core ``biloc_core`` and the rclpy layer ``biloc_ros``."""

from __future__ import annotations

from glob import glob

from setuptools import Extension, find_packages, setup

PACKAGE = "biloc_ros"

# The packed 1-bit kernels: a plain C99 core (biloc_core/kernels/csrc) + a thin CPython binding. x86 SIMD paths carry
# per-function target attributes and are picked at run time, so the default flags keep the module portable.
_KERNEL_SOURCES = ["biloc_core/kernels/_bitkernels.c"] + sorted(glob("biloc_core/kernels/csrc/bk_*.c"))
BITKERNELS = Extension(
    "biloc_core.kernels._bitkernels",
    sources=_KERNEL_SOURCES,
    depends=sorted(glob("biloc_core/kernels/csrc/*.h")),
    extra_compile_args=["-O3", "-std=c99", "-ffp-contract=off", "-fno-strict-aliasing"],
    extra_link_args=["-pthread"],
    libraries=["m"],
)

# Single-pass range-image projection; biloc_core/projection.py holds its NumPy reference and falls back to it.
PROJECTION = Extension(
    "biloc_core._projection", ["biloc_core/_projection.c"], extra_compile_args=["-O3", "-std=c99"], libraries=["m"]
)

# One-pass forward / backward of the attention-matrix quantizers for training; quantizers.py holds the torch reference.
# -fno-trapping-math lets gcc turn the selects into vector blends (values unchanged; only FP exception flags differ),
# -ffp-contract=off keeps the float32 arithmetic in torch's order (no FMA), so the forward is bit-equal.
ATTNQUANT = Extension(
    "biloc_core.binary._attnquant",
    ["biloc_core/binary/_attnquant.c"],
    extra_compile_args=["-O3", "-std=c99", "-ffp-contract=off", "-fno-trapping-math"],
    libraries=["m"],
)

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["biloc_core", "biloc_core.*", "biloc_ros", "biloc_ros.*"]),
    package_data={
        "biloc_core": ["py.typed"],
        "biloc_core.kernels": ["csrc/*.c", "csrc/*.h", "csrc/Makefile"],
        "biloc_core.default_model": ["*.safetensors"],  # the shipped default model (docs/demo-model.md)
    },
    ext_modules=[BITKERNELS, PROJECTION, ATTNQUANT],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/models", sorted(glob("biloc_core/default_model/*.safetensors"))),
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.xml"))),
    ],
    python_requires=">=3.10",
    zip_safe=False,
    maintainer="BiLoc-ROS developers",
    maintainer_email="biloc-ros@example.org",
    description="1-bit vision-transformer LiDAR global localization for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "biloc = biloc_core.cli:main",
            "replay = biloc_ros.replay:main",
            "record = biloc_ros.record:main",
            "localizer = biloc_ros.localizer:main",
        ],
    },
)
