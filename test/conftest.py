"""Shared fixtures: the real bags of ../shared/data/real and small bag builders."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def one_thread():
    """One torch intra-op thread for the test, restored after: tiny models run faster without intra-op
    synchronisation on a loaded 2-core machine, torch's float reductions are reproducible, and the node runs so."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def float64_default():
    """float64 as torch's default dtype for exact comparisons; the previous default is restored after the test."""
    import torch

    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


_CANDIDATES = ([Path(os.environ["BILOC_SHARED"])] if os.environ.get("BILOC_SHARED") else []) + [
    REPO.parent / "shared",
    REPO / "shared",
]
#: the project's shared folder (real bags): $BILOC_SHARED, else ../shared beside the clone, else ./shared; where none
#: holds data/real (a bare clone) the paths below still exist as names, and the tests marked ``real_bags`` say so
SHARED = next((c for c in _CANDIDATES if (c / "data" / "real").is_dir()), _CANDIDATES[0])
REAL = SHARED / "data" / "real"
VLP32C = REAL / "vlp32c_garage"
OUSTER = {name: REAL / "ouster_os1_32" / name for name in ("os1_32_g", "os2_32_u0", "os0_32_u1")}
REAL_BAGS = [VLP32C, *OUSTER.values()]


def missing_real_bags() -> list[Path]:
    """The real bags (directories) that are not there."""
    return [b for b in REAL_BAGS if not b.is_dir()]


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A test marked ``real_bags`` (or using the ``real_bags`` fixture) without the bags: skipped with what is
    missing and where it was looked for; under CI ($CI set) a failure, so CI never passes without them."""
    if item.get_closest_marker("real_bags") is None and "real_bags" not in getattr(item, "fixturenames", ()):
        return
    missing = missing_real_bags()
    if missing:
        looked = ", ".join(str(c / "data" / "real") for c in _CANDIDATES)
        msg = (
            f"needs the real bags of shared/data/real: missing {[str(m.relative_to(REAL)) for m in missing]} "
            f"(looked in {looked}; set BILOC_SHARED to the folder that holds data/real)"
        )
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="session")
def real_bags() -> list[Path]:
    return REAL_BAGS


# -- ROS integration (test/ros_harness.py) ---------------------------------------------------------------------------
@pytest.fixture(scope="session")
def ros_prefix(tmp_path_factory):
    """The package colcon-built once per run into a temporary prefix (a ``ros_harness.RosPrefix``): ``.env`` for
    child processes, ``.executable(name)`` resolved as ``ros2 run biloc_ros name``. Also sets the DDS environment
    (own ROS_DOMAIN_ID, localhost discovery, the shipped large-SHM profile limited to loopback) in os.environ
    before any rclpy.init. Parallel pytest runs on one machine: set BILOC_TEST_DOMAIN_ID to a distinct id each."""
    from ros_harness import build_package, configure_dds_env, loopback_shm_profile

    configure_dds_env(loopback_shm_profile(tmp_path_factory.mktemp("dds")))
    return build_package(tmp_path_factory.mktemp("colcon"))


@pytest.fixture
def ros_client(ros_prefix):
    """A ``ros_harness.RosClient`` (own rclpy Context, node, executor) for one test, shut down after it."""
    from ros_harness import RosClient

    client = RosClient()
    yield client
    client.close()


@pytest.fixture(scope="session")
def tf2_msgs_env(ros_prefix, tmp_path_factory):
    """The tf2_msgs stand-in built once per run (a ``ros_harness.Tf2Msgs``), already importable in the test process;
    ``.with_env(ros_prefix.env)`` is the environment in which a child process imports it too (``ros_prefix.env``
    itself stays without it). On a real ROS install it is the real package and nothing is built."""
    from ros_harness import build_tf2_msgs

    tf2 = build_tf2_msgs(tmp_path_factory.mktemp("tf2_ws"))
    tf2.activate()
    return tf2
