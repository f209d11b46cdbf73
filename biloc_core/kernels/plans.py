"""Model-specific block plans: whole binary blocks run as ONE C call each, mirroring ``csrc/bk_trunk.c`` and
``csrc/bk_decode.c``: :class:`TransformerPlan` (encoder / decoder layers, BHViT's MSMHA), :class:`DecoderPlan`
(the whole DDIM decode) and :class:`MSGDCPlan` (BHViT's multi-scale grouped dilated conv blocks)."""

from __future__ import annotations

from typing import Any

import numpy as np

from biloc_core.errors import KernelError
from biloc_core.geometry import POSE_DIM
from biloc_core.kernels import _bitkernels as _bk
from biloc_core.kernels.conv import PackedConv
from biloc_core.kernels.dispatch import _pid, _run, _vec, resolve_path
from biloc_core.kernels.packing import PackedMatrix

#: Fields of one layer of the flat description of :class:`TransformerPlan`, in the order of the C core's ``BK_TL_*``
#: enum (``csrc/bitkernels.h``): five integers, then float vectors (None where optional), then six linears.
TL_INT_FIELDS: tuple[str, ...] = ("d", "heads", "ffn", "planes", "mult")
TL_VEC_FIELDS: tuple[str, ...] = (
    "n1_s", "n1_t", "n2_s", "n2_t", "thr_q", "thr_k", "thr_v", "level_alpha", "level_zp",
    "ctx_s", "ctx_t", "ctx_gamma", "ctx_slope", "ctx_zeta", "ls_attn_s", "ls_attn_m", "ls_mlp_s", "ls_mlp_m",
)  # fmt: skip
TL_OPTIONAL: frozenset[str] = frozenset({"ls_attn_s", "ls_attn_m", "ls_mlp_s", "ls_mlp_m", "offset", "bias"})
TL_LINEARS: tuple[str, ...] = ("q", "k", "v", "o", "fc1", "fc2")
TL_LIN_FIELDS: tuple[str, ...] = ("w", "offset", "scale", "bias", "bn_s", "bn_t", "gamma", "slope", "zeta")


#: The extra fields of a BHViT MSMHA block (``BK_MS_*``): integers H, W, wh, ww, shift_taps and float vectors.
MS_FIELDS: tuple[str, ...] = (
    "H", "W", "wh", "ww", "a1", "ln_g", "ln_b", "ln_eps", "parm", "shift_taps", "shift_w", "shift_b",
)  # fmt: skip
_MS_INTS = frozenset({"H", "W", "wh", "ww", "shift_taps"})


class TransformerPlan:
    """Fully binary transformer blocks run by ONE C call (math in ``csrc/bitkernels.h``).

    ``kind="layers"``: pre-norm encoder layers on B sequences of L tokens (``bk_transformer_f32``, the students'
    decoder trunk); ``kind="msmha"``: BHViT MSMHA blocks on B images of an H x W token grid (``bk_msmha_f32``).
    ``layers``: one dict per layer with the integers of :data:`TL_INT_FIELDS` (``mult`` 1 for 1-bit attention, 3
    for BHViT's 2-bit), the float32 vectors of :data:`TL_VEC_FIELDS` ((d,) each, ``level_alpha`` / ``level_zp``
    (heads,); LayerScales None when absent) and, under each name of :data:`TL_LINEARS`, a dict with ``w`` (the
    :class:`PackedMatrix` of the binary weight) and the vectors ``offset`` (K,) or None, ``scale``, ``bias`` (or
    None), ``bn_s``, ``bn_t``, ``gamma``, ``slope``, ``zeta`` (N,); for "msmha" also :data:`MS_FIELDS` (``ln_eps``
    a float, ``shift_w`` (d, shift_taps) or None when ``shift_taps`` is 0). Everything is copied once into three
    flat blobs (float32 values, uint64 weight words, an int64 table of offsets) that the C core checks and reads.
    """

    def __init__(self, layers: list[dict[str, Any]], *, kind: str = "layers", path: str | None = None):
        if kind not in ("layers", "msmha"):
            raise KernelError(f"transformer: kind must be 'layers' or 'msmha', found {kind!r}")
        fields, lin0, lin_fields, ms_fields = _bk.transformer_fields()[:4]
        n_vec = len(TL_INT_FIELDS) + len(TL_VEC_FIELDS)
        expected = (n_vec + len(TL_LINEARS) * len(TL_LIN_FIELDS), n_vec, len(TL_LIN_FIELDS))
        if (fields, lin0, lin_fields) != expected or ms_fields != fields + len(MS_FIELDS):
            raise KernelError(f"transformer: the C core's table layout {(fields, lin0, lin_fields)} is not {expected}")
        floats: list[np.ndarray] = []
        words_: list[np.ndarray] = []
        table = [len(layers), ms_fields if kind == "msmha" else fields]
        n_f = n_w = 0

        def put(v: Any, n: int, name: str) -> int:
            nonlocal n_f
            if v is None:
                if name not in TL_OPTIONAL:
                    raise KernelError(f"transformer: {name} is required, found None")
                return -1
            arr = _vec(np.asarray(v, dtype=np.float32).reshape(-1), n, name)
            assert arr is not None
            floats.append(arr)
            n_f += n
            return n_f - n

        self.kind = kind
        self.d = int(layers[0]["d"]) if layers else 0
        self._macs: list[tuple[int, int]] = []  # per layer: binary MACs of q, k, v per attention row; of o, fc1, fc2
        self._attn: list[tuple[int, int, int]] = []  # (heads, head_dim, planes) per layer
        self._geom: list[tuple[int, int, int, int]] = []  # (H, W, wh, ww) per MSMHA block
        self.tap_widths: list[int] = []
        for layer in layers:
            d, heads, ffn = int(layer["d"]), int(layer["heads"]), int(layer["ffn"])
            if d != self.d:
                raise KernelError(f"transformer: every layer must have width {self.d}, found {d}")
            table += [int(layer[f]) for f in TL_INT_FIELDS]
            qkv_macs = row_macs = 0
            for f in TL_VEC_FIELDS:
                table.append(put(layer[f], heads if f.startswith("level_") else d, f))
            for name in TL_LINEARS:
                lin = layer[name]
                w: PackedMatrix = lin["w"]
                k, n = (ffn if name == "fc2" else d), (ffn if name == "fc1" else d)
                if (w.k, w.n) != (k, n):
                    raise KernelError(f"transformer: linear {name} must be {k} -> {n}, found {w.k} -> {w.n}")
                words_.append(np.ascontiguousarray(w.panels, dtype=np.uint64))
                table.append(n_w)
                n_w += w.panels.size
                table += [put(lin[f], k if f == "offset" else n, f) for f in TL_LIN_FIELDS[1:]]
                if name in ("q", "k", "v"):
                    qkv_macs += k * n
                else:
                    row_macs += k * n
            self._macs.append((qkv_macs, row_macs))
            if kind == "msmha":
                taps = int(layer["shift_taps"])
                for f in MS_FIELDS:
                    if f in _MS_INTS:
                        table.append(int(layer[f]))
                    elif f == "ln_eps":
                        table.append(put(np.float32(layer[f]), 1, f))
                    elif f == "shift_w":
                        table.append(put(layer[f], d * taps, f) if taps else -1)
                    elif f == "shift_b":
                        table.append(put(layer[f], d, f) if taps else -1)
                    else:
                        table.append(put(layer[f], d, f))
                self._geom.append(tuple(int(layer[f]) for f in ("H", "W", "wh", "ww")))  # type: ignore[arg-type]
            self._attn.append((heads, d // heads, int(layer["planes"])))
            self.tap_widths.append(ffn)
        self._table = np.asarray(table, dtype=np.int64)
        self._f = np.concatenate(floats) if floats else np.zeros(1, np.float32)
        self._w = np.concatenate(words_) if words_ else np.zeros(1, np.uint64)
        resolve_path(path)
        self.path_id = _pid(path)
        self.n_layers = len(layers)

    def _seq(self, i: int, b: int, seq: int) -> tuple[int, int, int]:
        """(attention sequences, their length, token rows) of layer i on a batch of b (sequences or images)."""
        if self.kind == "layers":
            return b, seq, b * seq
        h, w, wh, ww = self._geom[i]
        nw = (h // wh) * (w // ww)
        return b * nw, wh * ww + nw, b * h * w

    def binary_macs(self, b: int, seq: int = 0) -> int:
        """Binary MACs of one run on b sequences of ``seq`` tokens ("layers") or b images ("msmha"): linears,
        Q K^T and A V over its planes."""
        total = 0
        for i, (h, dh, planes) in enumerate(self._attn):
            n_seq, length, rows = self._seq(i, b, seq)
            total += n_seq * length * self._macs[i][0] + rows * self._macs[i][1]
            total += n_seq * h * dh * length * length * (1 + planes)
        return total

    def tap_sizes(self, b: int, seq: int = 0) -> list[tuple[int, int, int, int]]:
        """Per layer the float counts of its taps: (attention input, projection input, MLP input, MLP hidden)."""
        out = []
        for i, ffn in enumerate(self.tap_widths):
            n_seq, length, rows = self._seq(i, b, seq)
            out.append((n_seq * length * self.d, rows * self.d, rows * self.d, rows * ffn))
        return out

    def run(self, x: np.ndarray, taps: np.ndarray | None = None, *, path: str | None = None) -> np.ndarray:
        """x (B, L, d) C-contiguous float32 ("msmha": L = H W tokens of each image), IN PLACE -> x. ``taps``: None
        or a float32 array of ``sum(tap_sizes)`` values that receives each layer's binary-linear inputs (see the C
        header). ``path``: a dispatch path for this call (default: the plan's)."""
        if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous or x.ndim != 3:
            raise KernelError(f"transformer: expected a C-contiguous (B, L, d) float32 x, found {x.dtype} {x.shape}")
        if x.shape[2] != self.d:
            raise KernelError(f"transformer: expected width {self.d}, found {x.shape[2]}")
        pid = self.path_id if path is None else _pid(path)
        if self.kind == "msmha":
            h, w = self._geom[0][:2] if self._geom else (0, 0)
            if x.shape[1] != h * w:
                raise KernelError(f"transformer: expected {h} x {w} = {h * w} tokens per image, found {x.shape[1]}")
            _run(_bk.msmha, x, x.shape[0], self._table, self._f, self._w, taps, pid)
        else:
            _run(_bk.transformer, x, x.shape[0], x.shape[1], self._table, self._f, self._w, taps, pid)
        return x


#: Fields of the real parts of :class:`DecoderPlan`, in the order of the C core's ``BK_DEC_*`` enum.
DEC_FIELDS: tuple[str, ...] = (
    "d", "feat", "n_freqs", "time_dim", "hidden", "pivot_flag", "predict_x0", "freqs", "w_in", "b_in", "w_h1", "b_h1",
    "ln_g", "ln_b", "ln_eps", "w_h2", "b_h2",
)  # fmt: skip
_DEC_INTS = frozenset({"d", "feat", "n_freqs", "time_dim", "hidden", "pivot_flag", "predict_x0"})


class DecoderPlan:
    """The students' whole DDIM decode as ONE C call (``bk_ddim_decode_f32``; math in ``csrc/bitkernels.h``).

    ``trunk``: the :class:`TransformerPlan` (kind "layers") of the binary encoder layers; ``real``: the real-valued
    parts as float32 arrays, copied once into one blob: ``freqs`` (F,) of the harmonic pose embedding, ``w_in``
    (d, in_dim) and ``b_in`` (d,) of the input projection (in_dim = 6 (2F + 1) + time_dim + feat + pivot_flag, the
    [pose embedding, time embedding, feature, flag] order), the head ``w_h1`` (hidden, d), ``b_h1``, ``ln_g``,
    ``ln_b`` (hidden,), ``ln_eps`` (float), ``w_h2`` (6, hidden), ``b_h2`` (6,), and the integers ``feat``,
    ``time_dim``, ``pivot_flag`` (0 / 1), and ``predict_x0`` (optional, default 0: the head outputs the noise; 1: the
    pose x0, from which each step derives the noise). The weights are stored transposed (input-major) for the C
    loops.
    """

    def __init__(self, trunk: TransformerPlan, real: dict[str, Any]):
        if trunk.kind != "layers" or trunk.n_layers < 1:
            raise KernelError(f"decoder: expected a trunk of >= 1 encoder layers, found {trunk.kind} {trunk.n_layers}")
        if _bk.decoder_fields() != len(DEC_FIELDS):
            raise KernelError(f"decoder: the C core has {_bk.decoder_fields()} fields, expected {len(DEC_FIELDS)}")
        self.trunk = trunk
        d = trunk.d
        freqs = np.asarray(real["freqs"], np.float32).reshape(-1)
        f_, td, feat, flag = freqs.size, int(real["time_dim"]), int(real["feat"]), int(bool(real["pivot_flag"]))
        hidden = int(np.shape(real["w_h1"])[0])
        in_dim = POSE_DIM * (2 * f_ + 1) + td + feat + flag
        pred = int(real.get("predict_x0", 0))
        if pred not in (0, 1):
            raise KernelError(f"decoder: predict_x0 must be 0 or 1, found {pred}")
        ints = {"d": d, "feat": feat, "n_freqs": f_, "time_dim": td, "hidden": hidden, "pivot_flag": flag}
        ints["predict_x0"] = pred
        shapes = {
            "freqs": (f_,), "w_in": (d, in_dim), "b_in": (d,), "w_h1": (hidden, d), "b_h1": (hidden,),
            "ln_g": (hidden,), "ln_b": (hidden,), "ln_eps": (), "w_h2": (POSE_DIM, hidden), "b_h2": (POSE_DIM,),
        }  # fmt: skip
        table, floats, at = [len(DEC_FIELDS)], [], 0
        for name in DEC_FIELDS:
            if name in _DEC_INTS:
                table.append(ints[name])
                continue
            v = np.asarray(real[name], np.float32)
            if v.shape != shapes[name]:
                raise KernelError(f"decoder: {name} must have shape {shapes[name]}, found {v.shape}")
            v = np.ascontiguousarray(v.T if v.ndim == 2 else v).reshape(-1)  # (out, in) -> input-major
            table.append(at)
            floats.append(v)
            at += v.size
        self._table = np.asarray(table, np.int64)
        self._f = np.concatenate(floats).astype(np.float32)
        self.feat, self.time_dim = feat, td

    def binary_macs(self, m: int, n: int, steps: int) -> int:
        """Binary MACs of one decode of m sequences of n tokens over ``steps`` DDIM steps."""
        return int(steps) * self.trunk.binary_macs(m, n)

    def tap_sizes(self, m: int, n: int) -> list[tuple[int, int, int, int]]:
        """The trunk's taps of ONE step (a decode writes ``steps`` of these, step after step)."""
        return self.trunk.tap_sizes(m, n)

    def run(
        self,
        z: np.ndarray,
        x: np.ndarray,
        temb: np.ndarray,
        coef: np.ndarray,
        taps: np.ndarray | None = None,
        *,
        clip: np.ndarray | None = None,
        path: str | None = None,
    ) -> np.ndarray:
        """z (M, N, feat) and x (M, N, 6) C-contiguous float32 (x_T; IN PLACE -> the final x0), temb (S, time_dim)
        the time embeddings of the S timesteps, coef (S, 4) [sqrt(1 - a_t), sqrt(a_t), sqrt(a_next), sqrt(1 -
        a_next)] per step (the last row's next values unused). ``taps``: None or S * sum(tap_sizes) float32.
        ``clip``: None or (6,) float32 bounds >= 0 that every step's x0 estimate is clamped to (``x0_clip``)."""
        for name, a, nd in (("z", z, 3), ("x", x, 3), ("temb", temb, 2), ("coef", coef, 2)):
            if type(a) is not np.ndarray or a.dtype != np.float32 or not a.flags.c_contiguous or a.ndim != nd:
                raise KernelError(f"decoder: expected a C-contiguous {nd}-D float32 {name}, found {np.shape(a)}")
        m, n = x.shape[:2]
        s = temb.shape[0]
        if x.shape[2] != POSE_DIM or z.shape != (m, n, self.feat):
            raise KernelError(f"decoder: expected x ({m}, {n}, 6) and z ({m}, {n}, {self.feat}), found {z.shape}")
        if temb.shape != (s, self.time_dim) or coef.shape != (s, 4):
            raise KernelError(f"decoder: expected temb ({s}, {self.time_dim}) and coef ({s}, 4), found {coef.shape}")
        if clip is not None and (type(clip) is not np.ndarray or clip.dtype != np.float32 or clip.shape != (POSE_DIM,)):
            raise KernelError(f"decoder: clip must be None or a ({POSE_DIM},) float32 array, found {np.shape(clip)}")
        t = self.trunk
        pid = t.path_id if path is None else _pid(path)
        cl = None if clip is None else np.ascontiguousarray(clip)
        _run(_bk.ddim_decode, x, z, m, n, s, temb, coef, cl, t._table, t._f, t._w, self._table, self._f, taps, pid)
        return x


#: Fields of one BHViT MSGDC block (``BK_GC_*``, before its fc1 / fc2 linears and conv slots)
GC_FIELDS: tuple[str, ...] = (
    "d", "ffn", "H", "W", "groups", "n_dil", "n1_s", "n1_t", "thr", "mn_s", "mn_t", "n2_s", "n2_t", "ls_mlp_s",
    "ls_mlp_m", "shift_taps", "shift_w", "shift_b",
)  # fmt: skip
_GC_INTS = frozenset({"d", "ffn", "H", "W", "groups", "n_dil", "shift_taps"})
CV_FIELDS: tuple[str, ...] = ("dil", "w", "scale", "bias", "gamma", "slope", "zeta")
GC_MAX_DIL = 4


class MSGDCPlan:
    """BHViT MSGDC blocks (stages 1-2) run by ONE C call (``bk_msgdc_f32``; math in ``csrc/bitkernels.h``).

    ``blocks``: one dict per block with :data:`GC_FIELDS` (integers; float32 (d,) vectors; ``shift_w`` (d, taps)
    and ``shift_b`` None when ``shift_taps`` is 0; LayerScales None when absent), ``fc1`` / ``fc2`` dicts as in
    :class:`TransformerPlan`, and ``convs``: a list of ``n_dil`` dicts with ``dil``, ``w`` (a :class:`PackedConv`,
    3 x 3, ``groups``) and the (d,) vectors ``scale``, ``bias`` (or None), ``gamma``, ``slope``, ``zeta``.
    """

    def __init__(self, blocks: list[dict[str, Any]], *, path: str | None = None):
        fields, fc1_at, cv_fields = _bk.transformer_fields()[4:]
        expected = len(GC_FIELDS) + 2 * len(TL_LIN_FIELDS) + GC_MAX_DIL * len(CV_FIELDS)
        if (fields, fc1_at, cv_fields) != (expected, len(GC_FIELDS), len(CV_FIELDS)):
            raise KernelError(f"msgdc: the C core's table layout {(fields, fc1_at, cv_fields)} is not this one's")
        floats: list[np.ndarray] = []
        words_: list[np.ndarray] = []
        table = [len(blocks), fields]
        n_f = n_w = 0

        def put(v: Any, n: int, name: str, optional: bool = False) -> int:
            nonlocal n_f
            if v is None:
                if not optional:
                    raise KernelError(f"msgdc: {name} is required, found None")
                return -1
            arr = _vec(np.asarray(v, dtype=np.float32).reshape(-1), n, name)
            assert arr is not None
            floats.append(arr)
            n_f += n
            return n_f - n

        def put_words(a: np.ndarray) -> int:
            nonlocal n_w
            words_.append(np.ascontiguousarray(a, dtype=np.uint64).reshape(-1))
            n_w += words_[-1].size
            return n_w - words_[-1].size

        self._geom: list[tuple[int, int, int, int, int]] = []  # (H, W, d, F, conv MACs per token)
        for blk in blocks:
            d, ffn, taps = int(blk["d"]), int(blk["ffn"]), int(blk["shift_taps"])
            if len(blk["convs"]) != int(blk["n_dil"]) or not 1 <= int(blk["n_dil"]) <= GC_MAX_DIL:
                raise KernelError(f"msgdc: expected 1..{GC_MAX_DIL} convs, found {len(blk['convs'])}")
            for f in GC_FIELDS:
                if f in _GC_INTS:
                    table.append(int(blk[f]))
                elif f in ("shift_w", "shift_b"):
                    table.append(put(blk[f], d * taps if f == "shift_w" else d, f) if taps else -1)
                else:
                    table.append(put(blk[f], d, f, optional=f.startswith("ls_")))
            for name, (k, n) in (("fc1", (d, ffn)), ("fc2", (ffn, d))):
                lin = blk[name]
                w: PackedMatrix = lin["w"]
                if (w.k, w.n) != (k, n):
                    raise KernelError(f"msgdc: linear {name} must be {k} -> {n}, found {w.k} -> {w.n}")
                table.append(put_words(w.panels))
                table += [put(lin[f], k if f == "offset" else n, f, f in TL_OPTIONAL) for f in TL_LIN_FIELDS[1:]]
            groups = int(blk["groups"])
            for i in range(GC_MAX_DIL):
                if i >= len(blk["convs"]):
                    table += [0] + [-1] * (len(CV_FIELDS) - 1)
                    continue
                cv = blk["convs"][i]
                pc: PackedConv = cv["w"]
                if (pc.cout, pc.cin_g, pc.kh, pc.kw, pc.groups) != (d, d // groups, 3, 3, groups):
                    raise KernelError(f"msgdc: conv {i} must be {d} x {d // groups} x 3 x 3 in {groups} groups")
                table += [int(cv["dil"]), put_words(pc.words)]
                table += [put(cv[f], d, f, optional=f == "bias") for f in CV_FIELDS[2:]]
            self._geom.append((int(blk["H"]), int(blk["W"]), d, ffn, len(blk["convs"]) * 9 * d * (d // groups)))
        self._table = np.asarray(table, dtype=np.int64)
        self._f = np.concatenate(floats) if floats else np.zeros(1, np.float32)
        self._w = np.concatenate(words_) if words_ else np.zeros(1, np.uint64)
        resolve_path(path)
        self.path_id = _pid(path)

    def binary_macs(self, b: int, seq: int = 0) -> int:
        """Binary MACs of one run on b images: the convs (9 d / groups per output) and the MLP."""
        return sum(b * h * w * (conv + 2 * d * f) for h, w, d, f, conv in self._geom)

    def tap_sizes(self, b: int, seq: int = 0) -> list[tuple[int, int, int]]:
        """Per block the float counts of its taps: (conv input n, MLP input n2, MLP hidden h)."""
        return [(b * h * w * d, b * h * w * d, b * h * w * f) for h, w, d, f, _ in self._geom]

    def run(self, x: np.ndarray, taps: np.ndarray | None = None, *, path: str | None = None) -> np.ndarray:
        """x (B, H W, d) C-contiguous float32, IN PLACE -> x; ``taps`` None or ``sum(tap_sizes)`` float32 values."""
        h, w, d = self._geom[0][:3] if self._geom else (0, 0, 0)
        if type(x) is not np.ndarray or x.dtype != np.float32 or not x.flags.c_contiguous or x.ndim != 3:
            raise KernelError(f"msgdc: expected a C-contiguous (B, H W, d) float32 x, found {x.dtype} {x.shape}")
        if x.shape[1:] != (h * w, d):
            raise KernelError(f"msgdc: expected (B, {h * w}, {d}), found {x.shape}")
        pid = self.path_id if path is None else _pid(path)
        _run(_bk.msgdc, x, x.shape[0], self._table, self._f, self._w, taps, pid)
        return x
