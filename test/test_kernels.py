"""Packed 1-bit kernels: bit-exact against torch float matmul / conv on {-1,+1} and {0,1} values, every path."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from biloc_core import kernels as K
from biloc_core.errors import KernelError
from biloc_core.kernels import reference as ref

CSRC = Path(K.__file__).parent / "csrc"
PATHS = K.available_paths()


def _signs(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Real values whose signs are random, with exact zeros of both signs mixed in (sign(0) = +1)."""
    x = rng.standard_normal(shape).astype(np.float32)
    x[rng.random(shape) < 0.08] = 0.0
    x[rng.random(shape) < 0.04] = -0.0
    return x


def _tsign(x: np.ndarray) -> torch.Tensor:
    """torch float64 sign with sign(0) = +1."""
    t = torch.from_numpy(np.asarray(x, dtype=np.float32)).double()
    return torch.where(t < 0, -1.0, 1.0).double()


def test_dispatch_lists_and_refuses_missing_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    assert "scalar" in PATHS and set(PATHS) <= set(K.compiled_paths())
    assert K.best_path() == PATHS[-1] or K.best_path() in PATHS
    for missing in set(K.PATHS) - set(PATHS):  # e.g. avx512 on a CPU without VPOPCNTDQ, neon on x86
        with pytest.raises(KernelError, match=f"kernel path '{missing}' cannot run here"):
            K.gemm(K.pack_rows(np.ones((1, 3), np.float32)), K.pack_weights(np.ones((1, 3), np.float32)), path=missing)
    with pytest.raises(KernelError, match="expected one of"):
        K.resolve_path("avx3")
    monkeypatch.setenv(K.ENV_PATH, "scalar")
    assert K.resolve_path(None) == "scalar"
    one = K.pack_rows(np.ones((1, 3), np.float32))
    np.testing.assert_array_equal(K.gemm(one, K.pack_weights(np.ones((2, 3), np.float32))), [[3, 3]])
    monkeypatch.setenv(K.ENV_PATH, "bogus")
    with pytest.raises(KernelError, match="found 'bogus'"):
        K.resolve_path(None)
    with pytest.raises(KernelError, match="found 'bogus'"):  # the C core reads the variable on every call
        K.gemm(one, K.pack_weights(np.ones((2, 3), np.float32)))
    for missing in set(K.PATHS) - set(PATHS):
        monkeypatch.setenv(K.ENV_PATH, missing)
        with pytest.raises(KernelError, match="cannot run here"):
            K.binary_linear(np.ones((1, 3), np.float32), K.pack_weights(np.ones((2, 3), np.float32)))


def test_pack_rows_matches_reference_and_pads_with_zero() -> None:
    rng = np.random.default_rng(0)
    for k in (1, 63, 64, 65, 130):
        x = _signs(rng, (7, k))
        off = rng.standard_normal(k).astype(np.float32) * 0.3
        for path in PATHS:
            np.testing.assert_array_equal(K.pack_rows(x, path=path), ref.pack_rows(x))
            np.testing.assert_array_equal(K.pack_rows(x, off, path=path), ref.pack_rows(x, off))
        np.testing.assert_array_equal(K.unpack_bits(K.pack_rows(x), k), ref.sign(x).astype(np.float32))
        # padding bits beyond K are zero
        assert np.all(K.unpack_bits(K.pack_rows(x), ((k + 63) // 64) * 64)[:, k:] == 1.0)
    # a transposed (non-contiguous) view is read in place and packs like its copy
    v = _signs(rng, (70, 9))
    np.testing.assert_array_equal(K.pack_rows(v.T), K.pack_rows(np.ascontiguousarray(v.T)))
    np.testing.assert_array_equal(K.pack_weights(v.T).panels, K.pack_weights(np.ascontiguousarray(v.T)).panels)


@pytest.mark.parametrize("path", PATHS)
def test_gemm_int_float_and_bits_equal_torch(path: str) -> None:
    rng = np.random.default_rng(1)
    for m, n, k in [(1, 1, 1), (3, 5, 63), (7, 9, 65), (13, 17, 200), (5, 33, 300), (2, 8, 128), (9, 3, 1031)]:
        x, w = _signs(rng, (m, k)), _signs(rng, (n, k))
        want = (_tsign(x) @ _tsign(w).T).to(torch.int32).numpy()
        got = K.gemm(K.pack_rows(x, path=path), K.pack_weights(w), path=path)
        np.testing.assert_array_equal(got, want)
        scale = (rng.standard_normal(n) * 0.1).astype(np.float32)
        scale[::4] = -np.abs(scale[::4])
        scale[1::7] = 0.0
        bias = (rng.standard_normal(n) * 3).astype(np.float32)
        bias[::5] = -scale[::5] * rng.integers(-k, k + 1, size=bias[::5].shape)  # exact ties: acc * s + b == 0
        y_torch = torch.from_numpy(want).float() * torch.from_numpy(scale) + torch.from_numpy(bias)
        y = K.binary_linear(x, K.pack_weights(w), scale=scale, bias=bias, path=path)
        assert y.dtype == np.float32 and torch.equal(torch.from_numpy(y), y_torch)
        thr, flip = K.thresholds_from_affine(scale, bias, n, k)
        bits = K.gemm(K.pack_rows(x, path=path), K.pack_weights(w), out="bits", thr=thr, flip=flip, path=path)
        assert bits.shape == (m, K.words(n))
        np.testing.assert_array_equal(K.unpack_bits(bits, n) < 0, (y_torch < 0).numpy())
        assert np.all(K.unpack_bits(bits, K.words(n) * 64)[:, n:] == 1.0)  # padding bits of the output stay 0


def test_thresholds_exact_on_every_integer() -> None:
    rng = np.random.default_rng(2)
    k = 257
    scale = np.concatenate([rng.standard_normal(40) * 0.01, -np.abs(rng.standard_normal(20)), [0.0, -0.0, 1e-8]])
    scale = scale.astype(np.float32)
    bias = (rng.standard_normal(scale.shape[0]) * 2).astype(np.float32)
    bias[:10] = -scale[:10] * np.arange(-5, 5)  # ties
    thr, flip = K.thresholds_from_affine(scale, bias, scale.shape[0], k)
    acc = np.arange(-k, k + 1, dtype=np.int32)[:, None]
    decision = (acc < thr[None, :]) ^ flip[None, :].astype(bool)
    np.testing.assert_array_equal(decision, ref.threshold_bits(acc, scale, bias))
    assert np.all(flip[40:60] == 1) and np.all(flip[:40][scale[:40] > 0] == 0)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("planes", [1, 3])
def test_attention_levels_times_values_equal_torch(path: str, planes: int) -> None:
    rng = np.random.default_rng(3 + planes)
    for b, m, n, d in [(2, 5, 7, 9), (1, 16, 65, 33), (3, 3, 3, 128)]:
        levels = rng.integers(0, planes + 1, size=(b, m, n)).astype(np.float32)
        v = _signs(rng, (b, n, d))
        want = (torch.from_numpy(levels).double() @ _tsign(v)).to(torch.int32).numpy()
        np.testing.assert_array_equal(K.attn_v(levels, v, planes, path=path), want)
        np.testing.assert_array_equal(want, ref.levels_matmul(levels, v))


@pytest.mark.parametrize("path", PATHS)
def test_binary_qk_equals_torch(path: str) -> None:
    rng = np.random.default_rng(5)
    q, k = _signs(rng, (4, 7, 65)), _signs(rng, (4, 11, 65))
    want = (_tsign(q) @ _tsign(k).transpose(1, 2)).to(torch.int32).numpy()
    np.testing.assert_array_equal(K.qk(q, k, path=path), want)


CONV_CASES = [  # (N, C, H, W, Cout, groups, k, stride, pad, dilation)
    (1, 64, 8, 32, 64, 4, (3, 3), (1, 1), (1, 1), (1, 1)),  # MSGDC branch, dilation 1
    (1, 64, 8, 32, 64, 4, (3, 3), (1, 1), (3, 3), (3, 3)),  # dilation 3
    (2, 32, 4, 16, 32, 4, (3, 3), (1, 1), (5, 5), (5, 5)),  # dilation 5 larger than the grid
    (1, 16, 8, 32, 32, 1, (2, 2), (2, 2), (0, 0), (1, 1)),  # binary patch merging 2x2/s2
    (2, 12, 5, 9, 24, 3, (3, 2), (2, 1), (2, 0), (1, 2)),  # odd everything
    (1, 70, 3, 7, 16, 2, (3, 3), (1, 2), (1, 1), (2, 1)),  # Cin_g = 35: taps straddle words
]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("case", CONV_CASES)
def test_conv2d_equals_torch(path: str, case: tuple) -> None:
    n, c, h, wd, cout, groups, ks, stride, pad, dil = case
    rng = np.random.default_rng(sum(case[:6]))
    x = _signs(rng, (n, c, h, wd))
    w = _signs(rng, (cout, c // groups, *ks))
    want = F.conv2d(_tsign(x), _tsign(w), stride=stride, padding=pad, dilation=dil, groups=groups)
    want_nhwc = want.permute(0, 2, 3, 1).to(torch.int32).numpy()
    pw = K.pack_conv_weights(w, groups)
    kw = dict(stride=stride, padding=pad, dilation=dil, path=path)
    got = K.binary_conv2d(np.ascontiguousarray(x.transpose(0, 2, 3, 1)), pw, out="int32", **kw)
    np.testing.assert_array_equal(got, want_nhwc)
    np.testing.assert_array_equal(K.binary_conv2d(x, pw, layout="nchw", out="int32", **kw), want_nhwc)
    np.testing.assert_array_equal(ref.conv2d(x, w, stride, pad, dil, groups), want.numpy())
    scale = (rng.standard_normal(cout) * 0.2).astype(np.float32)
    scale[::3] *= -1
    bias = rng.standard_normal(cout).astype(np.float32)
    y_torch = want.float() * torch.from_numpy(scale)[:, None, None] + torch.from_numpy(bias)[:, None, None]
    y = K.binary_conv2d(x, pw, layout="nchw", scale=scale, bias=bias, **kw)
    assert torch.equal(torch.from_numpy(y), y_torch.permute(0, 2, 3, 1).contiguous())
    thr, flip = K.thresholds_from_affine(scale, bias, cout, c // groups * ks[0] * ks[1])
    bits = K.binary_conv2d(x, pw, layout="nchw", out="bits", thr=thr, flip=flip, **kw)
    np.testing.assert_array_equal(K.unpack_bits(bits, cout) < 0, (y_torch < 0).permute(0, 2, 3, 1).numpy())


@pytest.mark.parametrize("path", PATHS)
def test_threads_equal_single_thread(path: str) -> None:
    rng = np.random.default_rng(7)
    x, w = _signs(rng, (37, 333)), _signs(rng, (91, 333))
    a, pw = K.pack_rows(x), K.pack_weights(w)
    one = K.gemm(a, pw, threads=1, path=path)
    for t in (2, 3, 8):
        np.testing.assert_array_equal(K.gemm(a, pw, threads=t, path=path), one)
    xc = _signs(rng, (2, 8, 32, 64))
    pc = K.pack_conv_weights(_signs(rng, (64, 16, 3, 3)), 4)
    one_c = K.binary_conv2d(xc, pc, padding=1, out="int32", path=path)
    np.testing.assert_array_equal(K.binary_conv2d(xc, pc, padding=1, out="int32", threads=3, path=path), one_c)


def test_operand_errors_are_typed() -> None:
    pw = K.pack_weights(np.ones((4, 100), np.float32))
    with pytest.raises(KernelError, match="expected rows of >= 2 words"):
        K.gemm(K.pack_rows(np.ones((3, 60), np.float32)), pw)
    with pytest.raises(KernelError, match="expected uint64"):
        K.gemm(np.ones((3, 2), np.float32), pw)
    with pytest.raises(KernelError, match="expected 4 values"):
        K.gemm(K.pack_rows(np.ones((3, 100), np.float32)), pw, out="float32", scale=np.ones(3, np.float32))
    with pytest.raises(KernelError, match="expected thresholds"):
        K.gemm(K.pack_rows(np.ones((3, 100), np.float32)), pw, out="bits")
    with pytest.raises(KernelError, match="expected 64 channels"):
        K.binary_conv2d(np.ones((1, 4, 4, 32), np.float32), K.pack_conv_weights(np.ones((8, 16, 3, 3)), 4))
    with pytest.raises(KernelError, match="threads: expected >= 1"):
        K.gemm(K.pack_rows(np.ones((3, 100), np.float32)), pw, threads=0)


@pytest.mark.parametrize("path", PATHS)
def test_stream_counts_popcount(path: str) -> None:
    rng = np.random.default_rng(8)
    a = rng.integers(0, 2**63, size=256, dtype=np.uint64)
    b = rng.integers(0, 2**63, size=256, dtype=np.uint64)
    want = int(np.bitwise_count(a ^ b).sum())
    assert K.stream_xor_popcount(a, b, 3, path=path) == 3 * want


def _make(target: str, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["make", "-s", "-C", str(CSRC), target, f"OUT={out}"], capture_output=True, text=True, timeout=300
    )


def test_c_test_program_builds_and_passes(tmp_path: Path) -> None:
    res = _make("test", tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert " 0 failures" in res.stdout
    for path in PATHS:
        assert f"path {path:<6} checked" in res.stdout


def test_c_test_program_aarch64_under_qemu(tmp_path: Path) -> None:
    if shutil.which("aarch64-linux-gnu-gcc") is None or shutil.which("qemu-aarch64") is None:
        # CI installs them (`make cross-tools` in .ci/run): there a missing tool is a failure, not a skip
        if os.environ.get("CI"):
            pytest.fail("CI needs gcc-aarch64-linux-gnu and qemu-user: run `make cross-tools`")
        pytest.skip("needs gcc-aarch64-linux-gnu and qemu-user: `make cross-tools` (root) installs them")
    res = _make("test-aarch64", tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "path neon   checked" in res.stdout and " 0 failures" in res.stdout
