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
    """A test marked ``real_bags`` without the bags: skipped with what is missing and where it was looked for;
    under CI ($CI set) a failure, so CI never passes without them."""
    if item.get_closest_marker("real_bags") is None:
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
