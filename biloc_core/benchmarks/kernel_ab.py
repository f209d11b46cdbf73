"""Two builds of the kernel extension side by side in ONE process: a paired A/B of the per-scan cost.

Usage: ``python -m biloc_core.benchmarks.kernel_ab --base OTHER/_bitkernels....so [--repeats N] [--json OUT]``.
The other build (e.g. main's, built with ``setup.py build_ext --inplace`` in a checkout of it) is loaded as a second
module object; the deploy model (random weights of the paper-scale ``biloc`` preset) is built once, and every
measurement alternates the two builds call by call (the kernels modules' binding reference swapped), so that both see
the same machine load. Both builds must share the binding's calls and flat table layouts. Per dispatch path it reports
the median time of each build and the median of the per-pair ratios base / this, and checks that both builds give the
same bits (encodings, decodes); where both builds have the core's profile, also the per-scan parts of each
(:func:`biloc_core.deploy.scan_cost.scan_cost`). Times are process CPU ms per call (one thread).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import Any

import numpy as np
import torch

import biloc_core.kernels  # noqa: F401  (its submodules below are loaded by it)

# the modules that call the binding through their `_bk` (by module path: the package re-exports a function `gemm`)
_USERS = tuple(
    importlib.import_module(f"biloc_core.kernels.{name}")
    for name in ("conv", "dispatch", "gemm", "packing", "peak", "plans")
)


def load_build(path: str) -> ModuleType:
    """The extension module in file ``path`` as a separate module object (not put in sys.modules)."""
    spec = importlib.util.spec_from_file_location("_bitkernels", path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load a kernel build from {path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@contextmanager
def using(build: ModuleType) -> Iterator[None]:
    """Every kernel call inside goes through ``build``."""
    before = [m._bk for m in _USERS]
    for m in _USERS:
        m._bk = build
    try:
        yield
    finally:
        for m, b in zip(_USERS, before, strict=True):
            m._bk = b


def _cpu_ms(fn: Callable[[], Any]) -> float:
    c0 = time.process_time()
    fn()
    return (time.process_time() - c0) * 1e3


def paired(cases: dict[str, Callable[[], Any]], builds: dict[str, ModuleType], repeats: int) -> dict[str, Any]:
    """Per case: each build's calls interleaved (warm-up first), median CPU ms per build, median pair ratio."""
    (na, a), (nb, b) = builds.items()
    out: dict[str, Any] = {}
    for case, fn in cases.items():
        for build in (a, b):
            with using(build):
                fn()
        ta, tb = [], []
        for _ in range(repeats):
            with using(a):
                ta.append(_cpu_ms(fn))
            with using(b):
                tb.append(_cpu_ms(fn))
        out[case] = {
            f"{na}_ms": float(np.median(ta)),
            f"{nb}_ms": float(np.median(tb)),
            f"{na}_over_{nb}": float(np.median(np.asarray(ta) / np.asarray(tb))),
        }
    return out


def run(base_path: str, repeats: int = 15, steps: int = 10, paths: list[str] | None = None) -> dict[str, Any]:
    """The A/B of the base build at ``base_path`` against this tree's build (see the module docstring)."""
    from biloc_core import kernels as K
    from biloc_core.deploy import to_deploy
    from biloc_core.deploy.scan_cost import cpu_model, forced_path, scan_cost
    from biloc_core.models.registry import build_model, get_config

    builds = {"base": load_build(base_path), "this": _USERS[-1]._bk}
    paths = [p for p in K.available_paths() if p != "scalar"] if paths is None else paths
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = to_deploy(build_model(get_config("biloc")).eval())
    dec = model.kernel_decode
    temb, coef = dec._schedule(steps)
    rng = np.random.default_rng(0)
    img1, img3 = torch.zeros(1, 5, 32, 512), torch.randn(3, 5, 32, 512, generator=torch.Generator().manual_seed(0))
    cached = torch.zeros(1, 3, model.feature_dim)
    gen = torch.Generator().manual_seed(0)
    res: dict[str, Any] = {"cpu": cpu_model(), "steps": steps, "repeats": repeats, "base": base_path, "paths": {}}
    with torch.inference_mode():
        cases: dict[str, Callable[[], Any]] = {"encode 1 frame": lambda: model.encode(img1)}
        inputs = {}
        for k in (1, 4, 8):
            z = rng.standard_normal((k, 3, dec.plan.feat)).astype(np.float32)
            x = rng.standard_normal((k, 3, 6)).astype(np.float32)
            inputs[k] = (z, x)
            cases[f"decode K={k} (C call)"] = lambda z=z, x=x: dec.plan.run(z, x.copy(), temb, coef)

        def node() -> None:
            f = model.encode(img1)
            model.decode_window(torch.cat([cached[:, :2], f.reshape(1, 1, -1)], dim=1), steps=steps, k=8, generator=gen)

        def paper() -> None:
            model.decode_window(model.encode(img3).reshape(1, 3, -1), steps=steps, k=1, generator=gen)

        cases["node basis (1 encoding + K=8 decode)"] = node
        cases["paper basis (3 encodings + K=1 decode)"] = paper
        for path in paths:
            with forced_path(path):
                same = {}
                for k, (z, x) in inputs.items():
                    outs = []
                    for build in builds.values():
                        with using(build):
                            outs.append(dec.plan.run(z, x.copy(), temb, coef).view(np.uint32).copy())
                    same[f"decode K={k}"] = bool(np.array_equal(*outs))
                encs = []
                for build in builds.values():
                    with using(build):
                        encs.append(model.encode(img3).numpy().view(np.uint32).copy())
                same["encode"] = bool(np.array_equal(*encs))
                row: dict[str, Any] = {"bitwise_equal": same, "times": paired(cases, builds, repeats)}
                row["parts"] = {}
                for name, build in builds.items():
                    if hasattr(build, "profile_enable"):
                        with using(build):
                            row["parts"][name] = scan_cost(model, steps=steps, repeats=repeats, paths=[path])
                res["paths"][path] = row
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the other build's extension file (_bitkernels*.so)")
    ap.add_argument("--repeats", type=int, default=15, help="pairs per case (default 15)")
    ap.add_argument("--paths", nargs="+", default=None, help="dispatch paths (default: every SIMD path here)")
    ap.add_argument("--json", default=None, help="also write the result as JSON to this file")
    args = ap.parse_args(argv)
    from biloc_core.deploy.scan_cost import scan_cost_lines

    res = run(args.base, args.repeats, paths=args.paths)
    print(f"# {res['cpu']}; base build {res['base']}; {res['repeats']} pairs per case, process CPU ms per call")
    for path, row in res["paths"].items():
        print(f"[{path}] bitwise equal: {row['bitwise_equal']}")
        for case, t in row["times"].items():
            print(f"[{path}] {case:<40} base {t['base_ms']:8.2f}  this {t['this_ms']:8.2f}  "
                  f"base/this {t['base_over_this']:.3f}")  # fmt: skip
        for name, parts in row["parts"].items():
            print("\n".join(f"[{path}] {name}: {line}" for line in scan_cost_lines(parts)[1:]))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
