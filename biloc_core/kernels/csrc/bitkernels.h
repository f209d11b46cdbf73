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

/* ---- whole binary transformer layers (one C call for the students' decoder trunk) ---- */
/* One binary linear layer with its real-valued tail, as the deploy runtime runs it on token rows x (M, K):
 *     y   = fl(fl(acc * scale_j) + bias_j),  acc = sum_k sign(x_k - offset_k) sign(W_jk)   (the packed XOR GEMM)
 *     out = RPReLU(fl(fl(y * bn_s_j) + bn_t_j) + res),  RPReLU(t) = (u >= 0 ? u : slope_j u) + zeta_j, u = t - gamma_j
 * every step one IEEE float32 operation in that order (no FMA); res is the block's real shortcut. */
typedef struct {
    const uint64_t *w;                 /* sign bits of W (N, K) in panels: bk_panel_words(N, bk_words(K)) words */
    size_t N, K;
    const float *offset;               /* K: input threshold beta; NULL: the input is already +-1 (bit = x < 0) */
    const float *scale, *bias;         /* N: rho = mean |W_j| (required) and the real bias (NULL: none) */
    const float *bn_s, *bn_t;          /* N: the folded BatchNorm after the linear (required) */
    const float *gamma, *slope, *zeta; /* N: RPReLU (required) */
} bk_block_linear;

/* One fully binary pre-norm transformer encoder layer (biloc_core.binary.attention.BinaryTransformerEncoderLayer with
 * BatchNorm token norms folded to x * s + t, no K/V reduction, a quantised attention matrix), width d, h heads of
 * dh = d / h channels, MLP width F = r d, on B sequences of L tokens (rows t = b L + i of x, T = B L rows):
 *     n  = x * n1_s + n1_t
 *     q  = RPReLU_q(BN_q(Lin_q n) + n),  k, v likewise                                     (bk_block_linear)
 *     S  = sign(q - thr_q) sign(k - thr_k)^T per sequence and head (XOR GEMM, integers in [-dh, dh])
 *     P  = softmax_j(S / sqrt(dh)),  lev = clamp(round_half_even((mult P) / alpha_h + zp_h), 0, planes)
 *     C  = alpha_h (lev sign(v - thr_v))              (AND-popcount GEMM summed over `planes` {0,1} planes)
 *     c  = RPReLU_c((((C * ctx_s + ctx_t) + q) + k) + v)
 *     x += LS_attn(RPReLU_o(BN_o(Lin_o c) + c))                                  (LS(y) = y * s + m, or identity)
 *     n  = x * n2_s + n2_t
 *     h  = RPReLU_1(BN_1(Lin_fc1 n) + repeat_r(n))    (repeat_r: n's d channels concatenated r times, width F)
 *     p  = (sum_{u < r} h[:, c r + u]) / r            (the means of r consecutive channels, summed in order)
 *     x += LS_mlp(RPReLU_2(BN_2(Lin_fc2 h) + p))
 * 1-bit attention (BinaryViT): mult = 1, zp = 0, planes = 1, alpha = |alpha| clamped; 2-bit (BHViT): mult = 3. */
typedef struct {
    size_t d, heads, ffn;
    const float *n1_s, *n1_t, *n2_s, *n2_t;                 /* d: the two pre-norms */
    bk_block_linear q, k, v, o, fc1, fc2;                   /* q, k, v, o: d -> d; fc1: d -> F; fc2: F -> d */
    const float *thr_q, *thr_k, *thr_v;                     /* d: sign thresholds of Q, K, V */
    int planes;                                             /* attention levels 0 .. planes */
    float level_mult;                                       /* 1 (1-bit) or 3 (2-bit) */
    const float *level_alpha, *level_zp;                    /* heads: quantizer step and zero point */
    const float *ctx_s, *ctx_t, *ctx_gamma, *ctx_slope, *ctx_zeta; /* d: context norm + RPReLU */
    const float *ls_attn_s, *ls_attn_m, *ls_mlp_s, *ls_mlp_m;      /* d: LayerScales (NULL: none) */
} bk_tlayer;

/* Runs n_layers (<= 256) layers in order on x (B L rows of d floats, contiguous), in place. taps (optional): per layer
 * the float inputs of its binary linears, n (T d), c (T d), n of the MLP (T d), h (T F), layer after layer
 * (bk_tlayer_tap_floats values in all), for checking the binarisation decisions. One thread. */
int bk_transformer_f32(const bk_tlayer *layers, size_t n_layers, float *x, size_t B, size_t L, float *taps, int path);
size_t bk_tlayer_tap_floats(const bk_tlayer *layers, size_t n_layers, size_t T);

/* The layers from a flat description (what a binding hands over): table = {n_layers, BK_TL_FIELDS, then per layer
 * BK_TL_FIELDS int64 values indexed by the BK_TL_* enum below}; float fields are offsets (in floats) into f (nf
 * floats), -1 for NULL where allowed (bias, offset, LayerScales); weight fields offsets (in words) into w (nw words).
 * Every range is checked. Fills out[0 .. *n_layers - 1]; BK_ERR_ARG on any inconsistency. */
enum {
    BK_TL_D, BK_TL_HEADS, BK_TL_FFN, BK_TL_PLANES, BK_TL_MULT,
    BK_TL_N1S, BK_TL_N1T, BK_TL_N2S, BK_TL_N2T, BK_TL_THRQ, BK_TL_THRK, BK_TL_THRV, BK_TL_ALPHA, BK_TL_ZP,
    BK_TL_CS, BK_TL_CT, BK_TL_CG, BK_TL_CSL, BK_TL_CZ, BK_TL_LSAS, BK_TL_LSAM, BK_TL_LSMS, BK_TL_LSMM,
    BK_TL_LIN /* 6 linears (q, k, v, o, fc1, fc2) x BK_LIN_FIELDS from here */
};
enum { BK_LIN_W, BK_LIN_OFFSET, BK_LIN_SCALE, BK_LIN_BIAS, BK_LIN_BNS, BK_LIN_BNT, BK_LIN_GAMMA, BK_LIN_SLOPE,
       BK_LIN_ZETA, BK_LIN_FIELDS };
#define BK_TL_FIELDS (BK_TL_LIN + 6 * BK_LIN_FIELDS)
int bk_tlayers_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                          size_t nw, bk_tlayer *out, size_t max_layers, size_t *n_layers);

/* BHViT's stage-3/4 block (biloc_core.models.bhvit.MSMHABlock, the fused deploy runtime's ops) on B images of an
 * H x W token grid (rows b H W + i W + j of x, width d), windows wh x ww tiling it (nW windows, row-major):
 *     n   = x * n1_s + n1_t
 *     g   = a1 * MaxPool_w(n) + (1 - a1) * AvgPool_w(n)                       (nW global tokens per image)
 *     seq = LayerNorm(window tokens of n (row-major), then the nW global tokens)  (B nW sequences of wh ww + nW)
 *     c   = the attention of bk_tlayer on seq (q, k, v blocks, levels, A V, context RPReLU)
 *     m   = parm * c_local + (1 - parm) * up(mean over windows of c_global)     (nearest upsampling, torch's rule)
 *     x  += LS_attn(RPReLU_o(BN_o(Lin_o m) + m))
 *     n2  = x * n2_s + n2_t;  x = (x + MLP(n2)) + (shift_b + sum_t shift_w[c, t] n2[i, (j + t - R) mod W])
 * (MLP as in bk_tlayer; the shift branches are one circular depthwise 1 x (2R + 1) conv, shift_taps = 2R + 1, or
 * none when shift_taps = 0). The LayerNorm's moments are accumulated in double (torch: float, another order). */
typedef struct {
    bk_tlayer t;                   /* n1/n2 = norm1/norm2, attention, o = the output projection, MLP */
    size_t H, W, wh, ww;
    const float *a1, *ln_g, *ln_b, *parm; /* d */
    float ln_eps;
    size_t shift_taps;
    const float *shift_w, *shift_b; /* (d, shift_taps), (d) */
} bk_msmha;

/* n_blocks (<= 256) blocks (same d, H, W) in order on x in place; taps: per block the float inputs of its binary
 * linears: seq (B nW L d), m (T d), n2 (T d), h (T F) (bk_msmha_tap_floats values in all), or NULL. One thread. */
int bk_msmha_f32(const bk_msmha *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path);
size_t bk_msmha_tap_floats(const bk_msmha *blocks, size_t n_blocks, size_t B);
/* Flat description: per block BK_TL_FIELDS values (as bk_tlayers_from_table), then the BK_MS_* fields (float
 * offsets as there; LNEPS is the offset of one float). table = {n_blocks, BK_MS_FIELDS, rows...}. */
enum { BK_MS_H, BK_MS_W, BK_MS_WH, BK_MS_WW, BK_MS_A1, BK_MS_LNG, BK_MS_LNB, BK_MS_LNEPS, BK_MS_PARM,
       BK_MS_SHIFT_TAPS, BK_MS_SHIFT_W, BK_MS_SHIFT_B, BK_MS_EXTRA };
#define BK_MS_FIELDS (BK_TL_FIELDS + BK_MS_EXTRA)
int bk_msmha_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                        size_t nw, bk_msmha *out, size_t max_blocks, size_t *n_blocks);

/* BHViT's stage-1/2 block (biloc_core.models.bhvit.MSGDCBlock as the fused deploy runtime runs it) on B images of
 * an H x W token grid (rows b H W + i W + j of x, width d):
 *     n   = x * n1_s + n1_t
 *     y_k = fl(fl(acc_k * conv_scale_k) + conv_bias_k),  acc_k = the binary 3 x 3 conv (groups, dilation dil_k) of
 *           sign(n - thr) padded circularly in W and with zeros in H by dil_k (a zero tap counts 0)
 *     tot = sum_k RPReLU_k(y_k)  (in k order);  x = x + (tot * mn_s + mn_t)
 *     n2  = x * n2_s + n2_t;  x = (x + MLP(n2)) + shifts(n2)      (MLP and shifts as in bk_msmha) */
#define BK_GC_MAX_DIL 4
typedef struct {
    size_t d, H, W, groups, n_dil;
    size_t dil[BK_GC_MAX_DIL];
    const uint64_t *conv_w[BK_GC_MAX_DIL];            /* bk_pack_conv_weights_f32 layout, (d, d / groups, 3, 3) */
    const float *conv_scale[BK_GC_MAX_DIL], *conv_bias[BK_GC_MAX_DIL];      /* d (bias may be NULL) */
    const float *gamma[BK_GC_MAX_DIL], *slope[BK_GC_MAX_DIL], *zeta[BK_GC_MAX_DIL]; /* d: RPReLU after each conv */
    const float *n1_s, *n1_t, *thr, *mn_s, *mn_t, *n2_s, *n2_t;                /* d */
    bk_block_linear fc1, fc2;                                                    /* d -> F -> d */
    const float *ls_mlp_s, *ls_mlp_m;                                            /* d or NULL */
    size_t shift_taps;
    const float *shift_w, *shift_b;
} bk_msgdc;

/* n_blocks blocks (same d, H, W, F) in order on x in place; taps: per block n (T d), n2 (T d), h (T F), or NULL. */
int bk_msgdc_f32(const bk_msgdc *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path);
size_t bk_msgdc_tap_floats(const bk_msgdc *blocks, size_t n_blocks, size_t B);
/* Flat description: table = {n_blocks, BK_GC_FIELDS, rows}; per row the BK_GC_* values, fc1 and fc2 as
 * BK_LIN_FIELDS each from BK_GC_FC1, then BK_GC_MAX_DIL conv slots of BK_CV_FIELDS from BK_GC_CONV (n_dil used). */
enum { BK_GC_D, BK_GC_FFN, BK_GC_H, BK_GC_W, BK_GC_GROUPS, BK_GC_NDIL, BK_GC_N1S, BK_GC_N1T, BK_GC_THR, BK_GC_MNS,
       BK_GC_MNT, BK_GC_N2S, BK_GC_N2T, BK_GC_LSMS, BK_GC_LSMM, BK_GC_SHIFT_TAPS, BK_GC_SHIFT_W, BK_GC_SHIFT_B,
       BK_GC_FC1 };
enum { BK_CV_DIL, BK_CV_W, BK_CV_SCALE, BK_CV_BIAS, BK_CV_GAMMA, BK_CV_SLOPE, BK_CV_ZETA, BK_CV_FIELDS };
#define BK_GC_CONV (BK_GC_FC1 + 2 * BK_LIN_FIELDS)
#define BK_GC_FIELDS (BK_GC_CONV + BK_GC_MAX_DIL * BK_CV_FIELDS)
int bk_msgdc_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                        size_t nw, bk_msgdc *out, size_t max_blocks, size_t *n_blocks);

/* ---- the whole DDIM decode of the students' pose denoiser (one C call per decode) ---- */
/* biloc_core.models.denoiser.PoseDenoiser (binary trunk) inside biloc_core.diffusion.DiffusionSchedule.ddim_sample
 * on M sequences of N frame tokens (rows r = m N + i), S steps. Per step s (timestep t_s), per row:
 *     e   = x_k * freqs_f  (k < 6, f < F: index k F + f);  u = [sin e (6F), cos e (6F), x (6), temb_s, z_r, flag_r]
 *     h   = W_in u + b_in  (summed as ((b_in + W_z z_r + W_flag flag_r) + W_time temb_s) + W_harm [sin, cos, x],
 *           each part in input order: equal to one GEMV up to the rounding of the sum order; flag_r = [i == 0])
 *     h   = the binary trunk (bk_transformer_f32 on the M sequences)
 *     o   = W_h2 ReLU(LayerNorm(W_h1 h + b_h1)) + b_h2                     (LayerNorm as bk_msmha's: moments in double)
 *     predict_x0 = 0 (the network predicts the noise): eps = o, x0 = (x - c0_s eps) / c1_s
 *     predict_x0 = 1 (it predicts the pose):           x0 = o,  eps = (x - c1_s x0) / c0_s
 *     s < S - 1: x = c2_s x0 + c3_s eps                                     (c = coef[s]: sqrt(1 - a_t), sqrt(a_t),
 *                                                                            sqrt(a_next), sqrt(1 - a_next))
 *           with clip (optional, 6 bounds b_k >= 0): x0_k = x0_k < -b_k ? -b_k : (x0_k > b_k ? b_k : x0_k) first,
 *           after eps is formed
 *           (torch.clamp's values, NaN passing through)
 * and the result is the last step's x0 (written to x). Real GEMVs are plain C loops (weights stored transposed,
 * input-major, so each output channel's sum runs in input order); every binary product is the trunk's. */
typedef struct {
    const bk_tlayer *layers;
    size_t n_layers;                 /* the binary trunk, width d */
    size_t d, feat, n_freqs, time_dim, hidden;
    int pivot_flag;                  /* 1: a flag input (1 on frame 0 of every sequence) follows z */
    int predict_x0;                  /* 0: the head outputs the noise eps (DiffLoc); 1: the pose x0 */
    const float *freqs;              /* n_freqs */
    const float *w_in_t, *b_in;      /* (in_dim, d) with in_dim = 6 (2F + 1) + time_dim + feat + pivot_flag; d */
    const float *w_h1_t, *b_h1;      /* (d, hidden); hidden */
    const float *ln_g, *ln_b;        /* hidden */
    float ln_eps;
    const float *w_h2_t, *b_h2;      /* (hidden, 6); 6 */
} bk_decoder;

/* x (M N 6): x_T in, the final x0 out; z (M N feat); temb (S, time_dim); coef (S, 4); clip NULL or 6 bounds of the
 * x0 estimate. taps (optional): per step the trunk's taps (bk_tlayer_tap_floats(layers, n_layers, M N) values),
 * step after step. One thread. */
int bk_ddim_decode_f32(const bk_decoder *dec, const float *z, float *x, size_t M, size_t N, size_t S,
                       const float *temb, const float *coef, const float *clip, float *taps, int path);
/* Flat description of the real parts: table = {BK_DEC_FIELDS, then the BK_DEC_* values}; float fields are offsets
 * into f (nf floats), LNEPS the offset of one float. The trunk comes from bk_tlayers_from_table. */
enum { BK_DEC_D, BK_DEC_FEAT, BK_DEC_NFREQ, BK_DEC_TDIM, BK_DEC_HID, BK_DEC_PIVOT, BK_DEC_PRED, BK_DEC_FREQS,
       BK_DEC_WIN, BK_DEC_BIN, BK_DEC_WH1, BK_DEC_BH1, BK_DEC_LNG, BK_DEC_LNB, BK_DEC_LNEPS, BK_DEC_WH2, BK_DEC_BH2,
       BK_DEC_FIELDS };
int bk_decoder_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const bk_tlayer *layers,
                          size_t n_layers, bk_decoder *out);

/* ---- profile of the block and decode calls (benchmarks) ---- */
/* Seconds spent in the parts of the calls of the calling thread while enabled (CLOCK_MONOTONIC, two clock reads per
 * timed part; nothing but one flag test when disabled): BK_PROF_LINEAR the binary linears of the blocks (input
 * packing, XOR GEMM, scale + bias), BK_PROF_ATTN the binary attention products (Q K^T, levels x V, their operand
 * packing), BK_PROF_CONV the blocks' binary convs, BK_PROF_TRUNK whole bk_transformer_f32 calls, BK_PROF_BLOCKS whole
 * bk_msmha_f32 / bk_msgdc_f32 calls, BK_PROF_DECODE whole bk_ddim_decode_f32 calls (which include their trunks). */
enum { BK_PROF_LINEAR, BK_PROF_ATTN, BK_PROF_CONV, BK_PROF_TRUNK, BK_PROF_BLOCKS, BK_PROF_DECODE, BK_PROF_SLOTS };
void bk_profile_enable(int on);       /* 1: zero the slots and start accumulating (this thread); 0: stop */
void bk_profile_read(double *out);    /* the BK_PROF_SLOTS accumulated seconds */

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
