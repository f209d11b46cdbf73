/*
 * bitkernels.h - packed 1-bit (XNOR/XOR-popcount) kernels of BiLoc-ROS, plain C99.
 *
 * Conventions (shared by every function and every dispatch path):
 *  - Bit packing: a {-1,+1} value v is stored as bit 1 <=> v < 0; sign(0) = +1 (bit 0). A {0,1} value (one plane of a
 *    quantised attention matrix) is stored as bit 1 <=> value 1. Bit j of a packed row lives in 64-bit word j / 64 at bit
 *    j % 64 (LSB first), so on a little-endian machine byte j / 8 holds bits 8 (j / 8) .. 8 (j / 8) + 7.
 *    Padding bits (beyond the row length K) are always 0 in every packed operand; XOR and AND of zero padding are zero,
 *    so padding never changes a result.
 *  - Binary GEMM: C[i][j] = sum_k a[i][k] w[j][k] = K - 2 popcount(a_i XOR w_j) for {-1,+1} a and w.
 *    AND form ({0,1} a times {-1,+1} w): sum_k a[i][k] w[j][k] = popcount(a_i) - 2 popcount(a_i AND w_j), summed over
 *    `planes` activation planes (BHViT's attention levels {0..3} = three binary planes).
 *  - Weights (the right operand) live in panels of BK_NR = 8 columns: word (p, k, r) = word k of column 8 p + r, at
 *    w[(p * kw + k) * 8 + r]; columns past N are zero. One layout for every dispatch path.
 *  - Output transform: acc = base_i - 2 P_ij - corr_ij (base = K for XOR, popcount(a_i) for AND; corr: conv padding).
 *    INT32 stores acc; F32 stores fl(fl(acc * scale_j) + bias_j) (two roundings, no FMA, as torch's `acc * s + b`);
 *    BITS stores packed bits of the next binary layer, bit = (acc < thr_j) XOR flip_j: an exact integer threshold
 *    (see bk_thresholds_from_affine) that reproduces the F32 form's sign decision bit for bit.
 *
 * Dispatch paths: scalar (portable C, __builtin_popcountll), AVX2 (vpshufb nibble popcount + vpsadbw), AVX-512
 * (VPOPCNTQ; needs avx512f + avx512vpopcntdq), NEON (vcntq_u8, aarch64). x86 paths are compiled with per-function
 * target attributes, so one binary runs on any x86-64 and picks the best path at run time.
 * BK_PATH_AUTO resolves to the environment variable BILOC_KERNEL_PATH (scalar|avx2|avx512|neon|auto) when set, else to
 * the best path this CPU supports. A path the CPU lacks is refused with BK_ERR_UNSUPPORTED, never executed.
 */
#ifndef BILOC_BITKERNELS_H
#define BILOC_BITKERNELS_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define BK_NR 8 /* columns per weight panel */
#define BK_MR 4 /* rows per micro-kernel tile */

enum { BK_OK = 0, BK_ERR_ARG = -1, BK_ERR_UNSUPPORTED = -2, BK_ERR_NOMEM = -3, BK_ERR_THREAD = -4 };
enum { BK_PATH_AUTO = 0, BK_PATH_SCALAR = 1, BK_PATH_AVX2 = 2, BK_PATH_AVX512 = 3, BK_PATH_NEON = 4 };
enum { BK_OP_XOR = 0, BK_OP_AND = 1 };
enum { BK_OUT_INT32 = 0, BK_OUT_F32 = 1, BK_OUT_BITS = 2 };

/* ---- dispatch ---- */
const char *bk_path_name(int path);            /* "scalar", "avx2", "avx512", "neon", "auto" or "?" */
int bk_path_from_name(const char *name);       /* path id, or BK_ERR_ARG for an unknown name */
int bk_path_compiled(int path);                /* 1 if this build holds code for the path */
int bk_path_supported(int path);               /* 1 if compiled and the CPU (and OS) can execute it */
int bk_best_path(void);                        /* best supported path */
int bk_resolve_path(int requested);            /* supported path id, or BK_ERR_UNSUPPORTED / BK_ERR_ARG */
const char *bk_error_string(int code);

/* ---- packing ---- */
size_t bk_words(size_t nbits);                 /* ceil(nbits / 64) */
size_t bk_panel_words(size_t n, size_t kw);    /* ceil(n / 8) * kw * 8 */
/* x[i * sm + k * sk] for i < M, k < K (float32) -> out[i * ldo + k / 64]; bit = (x - offset[k]) < 0 (offset may be
 * NULL). ldo >= bk_words(K) words; the whole row incl. padding words up to ldo is written. */
int bk_pack_rows_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, ptrdiff_t sk, const float *offset,
                     uint64_t *out, size_t ldo, int path);
/* Integer levels q in {0..planes} (stored as float) -> `planes` {0,1} planes: plane p bit = q >= p + 1.
 * Plane p row i at out[p * plane_stride + i * ldo]. */
int bk_pack_levels_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, ptrdiff_t sk, int planes, uint64_t *out,
                       size_t ldo, size_t plane_stride);
/* Packed rows (N rows of kw words, stride ldr) -> panel layout (bk_panel_words(N, kw) words). */
void bk_pack_panels(const uint64_t *rows, size_t N, size_t kw, size_t ldr, uint64_t *panels);
/* Float rows x[n * sn + k * sk] (n < N output columns, k < K contraction) -> panels; bit = x < 0. */
int bk_pack_panels_f32(const float *x, size_t N, size_t K, ptrdiff_t sn, ptrdiff_t sk, uint64_t *panels);
/* Conv weights w[oc][c][i][j] (Cout, Cin / groups, kh, kw, contiguous float32) -> per group panels over the
 * im2col bit order (tap-major: bit (i * kw + j) * Cin_g + c); group g block at g * bk_panel_words(Cout_g, kwg),
 * kwg = bk_words(kh * kw * Cin_g). Returns the total words written via *n_words when not NULL. */
int bk_pack_conv_weights_f32(const float *w, size_t Cout, size_t Cin_g, size_t kh, size_t kw, size_t groups,
                             uint64_t *out, size_t *n_words);
size_t bk_conv_weight_words(size_t Cout, size_t Cin_g, size_t kh, size_t kw, size_t groups);

/* ---- binary GEMM ---- */
typedef struct {
    int op;                     /* BK_OP_XOR or BK_OP_AND */
    const uint64_t *a;          /* left operand: M packed rows, row stride lda words */
    size_t M, lda;
    int planes;                 /* AND: activation planes summed (>= 1); XOR: must be 1 */
    size_t plane_stride;        /* words between planes */
    const uint64_t *w;          /* right operand in panels (bk_panel_words(N, kw) words) */
    size_t N, K, kw;            /* output columns, contraction length in bits, words per row (>= bk_words(K)) */
    const int32_t *corr;        /* optional M x N integer correction subtracted from acc (row stride ldcorr) */
    size_t ldcorr;
    int out_kind;               /* BK_OUT_INT32 / BK_OUT_F32 / BK_OUT_BITS */
    const float *scale, *bias;  /* F32: per column; NULL scale = 1, NULL bias = 0 */
    const int32_t *thr;         /* BITS: per column threshold on acc */
    const uint8_t *flip;        /* BITS: per column 0/1 (NULL = all 0) */
    void *out;                  /* INT32/F32: elements, row stride ldo elements; BITS: bytes, row stride ldo bytes */
    size_t ldo;
} bk_gemm_desc;

int bk_gemm(const bk_gemm_desc *d, int path, int threads);

/* A binary linear layer on real inputs: packs x[i * sm + k] (M rows of K floats, bit = (x - offset_k) < 0) into a
 * temporary and runs bk_gemm (XOR) with the output transform of `out_kind` (scale/bias/thr/flip as bk_gemm_desc). */
int bk_linear_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, const uint64_t *w, size_t N,
                  int out_kind, const float *scale, const float *bias, const int32_t *thr, const uint8_t *flip,
                  void *out, size_t ldo, int path, int threads);

/* Binary Q K^T on real inputs: q (B, M, d), k (B, N, d) contiguous float32 -> out (B, M, N) int32 = sign(q) sign(k)^T */
int bk_qk_f32(const float *q, const float *k, size_t B, size_t M, size_t N, size_t d, int32_t *out, int path,
              int threads);

/* Quantised attention times binary values: levels (B, M, N) in {0..planes} and v (B, N, d) contiguous float32 ->
 * out (B, M, d) int32 = levels @ sign(v), as `planes` AND-popcount GEMMs per batch entry. */
int bk_attn_v_f32(const float *levels, const float *v, size_t B, size_t M, size_t N, size_t d, int planes,
                  int32_t *out, int path, int threads);

/* Exact integer thresholds for the BITS output: for column j, thr_j and flip_j such that for every integer acc in
 * [-K, K]: ((acc < thr_j) XOR flip_j) == (fl(fl(acc * scale_j) + bias_j) < 0). Negative scales flip the comparison. */
int bk_thresholds_from_affine(const float *scale, const float *bias, size_t N, size_t K, int32_t *thr, uint8_t *flip);

/* ---- binary grouped / dilated conv2d ---- */
typedef struct {
    const float *x;             /* input, x[n * sn + c * sc + h * sh + w * sw]; sc == 1 (channels last) is fastest */
    size_t N, C, H, W;
    ptrdiff_t sn, sc, sh, sw;
    const float *offset;        /* optional per input channel: bit = (x - offset[c]) < 0 */
    size_t groups, kh, kw, stride_h, stride_w, pad_h, pad_w, dil_h, dil_w;
    const uint64_t *w;          /* bk_pack_conv_weights_f32 output */
    size_t Cout;
    int out_kind;               /* as bk_gemm_desc; per output channel scale/bias/thr/flip */
    const float *scale, *bias;
    const int32_t *thr;
    const uint8_t *flip;
    void *out;                  /* rows = N * OH * OW pixels (n, oh, ow order), channels last: INT32/F32 Cout
                                   elements per row; BITS bk_words(Cout) words per row (Cout / groups % 8 == 0
                                   when groups > 1) */
} bk_conv_desc;

size_t bk_conv_out_dim(size_t in, size_t k, size_t stride, size_t pad, size_t dil);
int bk_conv2d(const bk_conv_desc *d, int path, int threads);

/* ---- peak measurement ---- */
/* sum over reps of sum_k popcount(a[k] XOR b[k]) (n words) with the path's plain XOR + popcount + ADD stream. */
uint64_t bk_stream_xor_popcount(const uint64_t *a, const uint64_t *b, size_t n, size_t reps, int path);
/* Named stream variants, for the peak table: "portable" (scalar path), "popcnt" (x86 POPCNT on the integer ALUs),
 * "avx2-vpshufb" (vector unit only), "avx2+popcnt" (both at once: the AVX2 path), "avx512-vpopcntq", "neon-cnt".
 * *ok is set to 0 (and 0 returned) when the variant is unknown or this CPU cannot run it. */
uint64_t bk_stream_variant(const char *variant, const uint64_t *a, const uint64_t *b, size_t n, size_t reps, int *ok);

#ifdef __cplusplus
}
#endif
#endif /* BILOC_BITKERNELS_H */
