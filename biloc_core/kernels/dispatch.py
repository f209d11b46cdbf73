"""Dispatch to the C core (binding ``_bitkernels``): the paths this build and CPU run, the path and thread
arguments every kernel takes, and the checks that turn NumPy arguments into the binding's buffers.

``path`` is one of :data:`PATHS` or ``None`` (the ``BILOC_KERNEL_PATH`` environment variable when set, else the
best path this CPU supports). A path the CPU lacks raises :class:`~biloc_core.errors.KernelError`; it is never
executed. ``threads`` splits the output tiles over POSIX threads (default 1).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.kernels import _bitkernels as _bk

PATHS: tuple[str, ...] = ("scalar", "avx2", "avx512", "neon")
ENV_PATH = "BILOC_KERNEL_PATH"
_PATH_IDS = {"auto": 0, "scalar": 1, "avx2": 2, "avx512": 3, "neon": 4}
_OUT_KINDS = {"int32": 0, "float32": 1, "bits": 2}
_OP_XOR, _OP_AND = 0, 1


def compiled_paths() -> list[str]:
    """Dispatch paths this build holds code for (x86-64: scalar, avx2, avx512; aarch64: scalar, neon)."""
    return list(_path_table()[0])


def available_paths() -> list[str]:
    """Dispatch paths this CPU (and OS) can execute, worst to best."""
    return list(_path_table()[1])


def best_path() -> str:
    """The fastest path this CPU supports."""
    return _path_table()[2]


@lru_cache(maxsize=1)
def _path_table() -> tuple[tuple[str, ...], tuple[str, ...], str]:
    """(compiled, supported, best): facts of this build and CPU, asked once (cpuid is slow inside a VM)."""
    info = {p: _bk.path_info(_PATH_IDS[p]) for p in PATHS}
    return (
        tuple(p for p in PATHS if info[p][1]),
        tuple(p for p in PATHS if info[p][2]),
        str(_bk.path_info(_bk.best_path())[0]),
    )


def resolve_path(path: str | None = None) -> str:
    """Name of the path a call with ``path`` runs on.

    ``None`` or ``"auto"``: ``$BILOC_KERNEL_PATH`` when set, else :func:`best_path`. Raises KernelError for an unknown
    name or a path this CPU cannot execute (e.g. ``"avx512"`` on a CPU without AVX-512 VPOPCNTDQ).
    """
    name = path if path not in (None, "auto") else (os.environ.get(ENV_PATH) or "auto")
    if name not in _PATH_IDS:
        raise KernelError(f"kernel path: expected one of {('auto', *PATHS)}, found {name!r}")
    if name == "auto":
        return best_path()
    if name not in _path_table()[1]:
        raise KernelError(
            f"kernel path {name!r} cannot run here: this CPU/build supports {available_paths()} "
            f"(compiled: {compiled_paths()})"
        )
    return name


def _pid(path: str | None) -> int:
    """Path id for the C core. None -> 0 (auto): the core itself reads $BILOC_KERNEL_PATH, cheaply, on every call."""
    return 0 if path is None else _PATH_IDS[resolve_path(path)]


def _run(fn: Callable[..., Any], *args: Any) -> Any:
    """Calls the binding; its errors (bad sizes, a refused path) become KernelError with the reason."""
    try:
        return fn(*args)
    except (ValueError, RuntimeError) as err:
        resolve_path(None)  # a bad $BILOC_KERNEL_PATH raises its own, clearer KernelError
        raise KernelError(f"{fn.__name__}: {err}") from err


def _threads(threads: int) -> int:
    if int(threads) < 1:
        raise KernelError(f"threads: expected >= 1, found {threads}")
    return int(threads)


# ---------------------------------------------------------------------------------------------------- arguments
def _f32_2d(x: np.ndarray, name: str) -> tuple[np.ndarray, int, int, bool]:
    """A float32 2-D view as (buffer, stride0, stride1, transposed) with element strides into a contiguous buffer."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise KernelError(f"{name}: expected a 2-D array, found shape {x.shape}")
    if x.flags.c_contiguous:
        return x, x.shape[1], 1, False
    if x.T.flags.c_contiguous:  # a transposed view: read it in place through its strides
        return x.T, 1, x.shape[0], True
    x = np.ascontiguousarray(x)
    return x, x.shape[1], 1, False


def _vec(v: np.ndarray | None, n: int, name: str, dtype: type = np.float32) -> np.ndarray | None:
    if v is None:
        return None
    if type(v) is np.ndarray and v.dtype == dtype and v.shape == (n,) and v.flags.c_contiguous:
        return v  # the common case, kept cheap
    out = np.ascontiguousarray(v, dtype=dtype).reshape(-1)
    if out.shape[0] != n:
        raise KernelError(f"{name}: expected {n} values, found {out.shape[0]}")
    return out
