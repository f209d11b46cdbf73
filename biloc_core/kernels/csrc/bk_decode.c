/* bk_decode.c - the students' whole DDIM decode in one call: pose embedding, input projection, the binary trunk
 * (bk_transformer_f32), the real head and the DDIM update, for every step (math in bitkernels.h, bk_decoder).
 *
 * The real-valued GEMMs (all rows of a step at once) are plain C loops over weights stored input-major (row k = the
 * outputs' weights of input k), so the inner loop runs over independent output channels (the compiler may vectorise
 * it without reassociating a sum) and each output's sum runs in input order, accumulated in double and rounded once.
 * Elementwise steps are one IEEE float32 operation each (built with -ffp-contract=off).
 */
#include "bk_internal.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define BK_POSE 6

/* out[r ldo + j] += sum_k in[r ldi + k] w_t[k n + j] (r < R, k < K, j < n): each output's sum in input order,
 * accumulated in double (rounded to float once by the caller: closer to the exact sum than any float order, so within
 * torch's own rounding of its GEMM). The same C body is compiled plain and, on x86, for AVX2 (the avx2 path) and
 * AVX-512 (the avx512 path) with GCC / Clang vector extensions: tiles of 4 rows x (2 vectors of V doubles) and of 1
 * row x 2V for the remaining rows (the decode's K = 1 has 3 rows per sequence) keep their accumulators in registers
 * over the whole sum, each weight converted once per tile. No FMA (-ffp-contract=off keeps every multiply and add
 * separately rounded) and no reassociation: every path gives the same bits as the scalar loop. */
#if defined(BK_X86) && defined(__GNUC__)
#define BK_DEF_TILES(V, TGT, vd, vf)                                                                                  \
    typedef double vd __attribute__((vector_size(8 * V)));                                                            \
    typedef float vf __attribute__((vector_size(4 * V)));                                                             \
    static inline __attribute__((always_inline, target(TGT))) vd vd##_ldf(const float *p) {                           \
        vf v;                                                                                                         \
        memcpy(&v, p, sizeof(v));                                                                                     \
        return __builtin_convertvector(v, vd);                                                                        \
    }                                                                                                                 \
    static inline __attribute__((always_inline, target(TGT))) vd vd##_ldd(const double *p) {                          \
        vd v;                                                                                                         \
        memcpy(&v, p, sizeof(v));                                                                                     \
        return v;                                                                                                     \
    }
BK_DEF_TILES(4, "avx2", bk_v4d, bk_v4f)
BK_DEF_TILES(8, "avx2,avx512f", bk_v8d, bk_v8f)
/* columns j0 .. j0 + 2V - 1 of rows r0 .. R - 1 (the caller then runs the scalar loop on rows r0 .. R - 1 no more) */
#define BK_TILES(V, vd)                                                                                               \
    for (; r0 + 4 <= R; r0 += 4) {                                                                                    \
        double *o = out + r0 * ldo + j0;                                                                              \
        const float *i0 = in + r0 * ldi;                                                                              \
        vd c00 = vd##_ldd(o), c01 = vd##_ldd(o + V), c10 = vd##_ldd(o + ldo), c11 = vd##_ldd(o + ldo + V);            \
        vd c20 = vd##_ldd(o + 2 * ldo), c21 = vd##_ldd(o + 2 * ldo + V), c30 = vd##_ldd(o + 3 * ldo);                 \
        vd c31 = vd##_ldd(o + 3 * ldo + V);                                                                           \
        for (k = 0; k < K; ++k) {                                                                                     \
            const float *wr = w_t + k * n + j0;                                                                       \
            const vd w0 = vd##_ldf(wr), w1 = vd##_ldf(wr + V);                                                        \
            const double a0 = (double)i0[k], a1 = (double)i0[ldi + k], a2 = (double)i0[2 * ldi + k];                  \
            const double a3 = (double)i0[3 * ldi + k];                                                                \
            c00 += a0 * w0, c01 += a0 * w1, c10 += a1 * w0, c11 += a1 * w1;                                           \
            c20 += a2 * w0, c21 += a2 * w1, c30 += a3 * w0, c31 += a3 * w1;                                           \
        }                                                                                                             \
        memcpy(o, &c00, 8 * V), memcpy(o + V, &c01, 8 * V), memcpy(o + ldo, &c10, 8 * V);                             \
        memcpy(o + ldo + V, &c11, 8 * V), memcpy(o + 2 * ldo, &c20, 8 * V), memcpy(o + 2 * ldo + V, &c21, 8 * V);     \
        memcpy(o + 3 * ldo, &c30, 8 * V), memcpy(o + 3 * ldo + V, &c31, 8 * V);                                       \
    }                                                                                                                 \
    for (; r0 < R; ++r0) {                                                                                            \
        double *o = out + r0 * ldo + j0;                                                                              \
        const float *i0 = in + r0 * ldi;                                                                              \
        vd c0 = vd##_ldd(o), c1 = vd##_ldd(o + V);                                                                    \
        for (k = 0; k < K; ++k) {                                                                                     \
            const float *wr = w_t + k * n + j0;                                                                       \
            const double a0 = (double)i0[k];                                                                          \
            c0 += a0 * vd##_ldf(wr), c1 += a0 * vd##_ldf(wr + V);                                                     \
        }                                                                                                             \
        memcpy(o, &c0, 8 * V), memcpy(o + V, &c1, 8 * V);                                                             \
    }
#define BK_TILE_AVX2 BK_TILES(4, bk_v4d)
/* AVX-512: nr (1 .. 8, a constant where inlined) rows x 16 columns, 2 nr accumulators of 8 doubles (<= 16 of the 32
 * vector registers), so that each weight vector is converted once per 8 rows */
static inline __attribute__((always_inline, target("avx2,avx512f"))) void
bk_tile_avx512(const int nr, const float *restrict in, size_t ldi, size_t K, const float *restrict w_t, size_t n,
               double *restrict o, size_t ldo) {
    bk_v8d c0[8], c1[8];
    size_t k;
    int r;
    for (r = 0; r < nr; ++r) c0[r] = bk_v8d_ldd(o + (size_t)r * ldo), c1[r] = bk_v8d_ldd(o + (size_t)r * ldo + 8);
    for (k = 0; k < K; ++k) {
        const bk_v8d w0 = bk_v8d_ldf(w_t + k * n), w1 = bk_v8d_ldf(w_t + k * n + 8);
        for (r = 0; r < nr; ++r) {
            const double a = (double)in[(size_t)r * ldi + k];
            c0[r] += a * w0, c1[r] += a * w1;
        }
    }
    for (r = 0; r < nr; ++r) memcpy(o + (size_t)r * ldo, &c0[r], 64), memcpy(o + (size_t)r * ldo + 8, &c1[r], 64);
}
#define BK_TILE_AVX512_CASE(n)                                                                                        \
    case n: bk_tile_avx512(n, in + r0 * ldi, ldi, K, w_t + j0, n_, out + r0 * ldo + j0, ldo); break
#define BK_TILE_AVX512                                                                                                \
    {                                                                                                                 \
        const size_t n_ = n;                                                                                          \
        for (; r0 + 8 <= R; r0 += 8) bk_tile_avx512(8, in + r0 * ldi, ldi, K, w_t + j0, n_, out + r0 * ldo + j0, ldo); \
        switch (R - r0) {                                                                                             \
            BK_TILE_AVX512_CASE(1); BK_TILE_AVX512_CASE(2); BK_TILE_AVX512_CASE(3); BK_TILE_AVX512_CASE(4);           \
            BK_TILE_AVX512_CASE(5); BK_TILE_AVX512_CASE(6); BK_TILE_AVX512_CASE(7);                                   \
        default: break;                                                                                               \
        }                                                                                                             \
        r0 = R;                                                                                                       \
    }
#endif
#define BK_NO_TILE
/* column blocks of NB (the tile's width); blocks narrower than NB (the last one) take the scalar loop */
#define BK_GEMM_ACC_BODY(NB, TILE)                                                                                    \
    size_t j0, k, r0, r, j;                                                                                           \
    for (j0 = 0; j0 < n; j0 += NB) {                                                                                  \
        const size_t nb = n - j0 < NB ? n - j0 : NB;                                                                  \
        r0 = 0;                                                                                                       \
        if (nb == NB) {                                                                                               \
            TILE                                                                                                      \
        }                                                                                                             \
        for (r = r0; r < R; ++r) {                                                                                    \
            double *o = out + r * ldo + j0;                                                                           \
            for (k = 0; k < K; ++k) {                                                                                 \
                const float *wr = w_t + k * n + j0;                                                                   \
                const double a = (double)in[r * ldi + k];                                                             \
                for (j = 0; j < nb; ++j) o[j] += a * (double)wr[j];                                                   \
            }                                                                                                         \
        }                                                                                                             \
    }

static void bk_gemm_acc_plain(const float *restrict in, size_t R, size_t ldi, size_t K, const float *restrict w_t,
                              size_t n, double *restrict out, size_t ldo) {
    BK_GEMM_ACC_BODY(8, BK_NO_TILE)
}

#if defined(BK_X86) && defined(__GNUC__)
__attribute__((target("avx2"))) static void bk_gemm_acc_avx2(const float *restrict in, size_t R, size_t ldi, size_t K,
                                                             const float *restrict w_t, size_t n, double *restrict out,
                                                             size_t ldo) {
    BK_GEMM_ACC_BODY(8, BK_TILE_AVX2)
}

__attribute__((target("avx2,avx512f"))) static void bk_gemm_acc_avx512(const float *restrict in, size_t R, size_t ldi,
                                                                       size_t K, const float *restrict w_t, size_t n,
                                                                       double *restrict out, size_t ldo) {
    BK_GEMM_ACC_BODY(16, BK_TILE_AVX512)
}
#endif

static void bk_gemm_acc(const float *in, size_t R, size_t ldi, size_t K, const float *w_t, size_t n, double *out,
                        size_t ldo, int path) {
#if defined(BK_X86) && defined(__GNUC__)
    if (path == BK_PATH_AVX512) {
        bk_gemm_acc_avx512(in, R, ldi, K, w_t, n, out, ldo);
        return;
    }
    if (path == BK_PATH_AVX2) {
        bk_gemm_acc_avx2(in, R, ldi, K, w_t, n, out, ldo);
        return;
    }
#endif
    (void)path;
    bk_gemm_acc_plain(in, R, ldi, K, w_t, n, out, ldo);
}

static void bk_to_float(const double *restrict in, size_t n, float *restrict out) {
    size_t j;
    for (j = 0; j < n; ++j) out[j] = (float)in[j];
}

static void bk_from_float(const float *restrict in, size_t n, double *restrict out) {
    size_t j;
    for (j = 0; j < n; ++j) out[j] = (double)in[j];
}

static size_t bk_decoder_in_dim(const bk_decoder *dec) {
    return BK_POSE * (2 * dec->n_freqs + 1) + dec->time_dim + dec->feat + (size_t)(dec->pivot_flag != 0);
}

static int bk_decoder_valid(const bk_decoder *dec) {
    return dec && dec->layers && dec->n_layers >= 1 && dec->n_layers <= 256 && dec->d == dec->layers[0].d &&
           (dec->predict_x0 == 0 || dec->predict_x0 == 1) &&
           dec->hidden > 0 && dec->freqs && dec->w_in_t && dec->b_in && dec->w_h1_t && dec->b_h1 && dec->ln_g &&
           dec->ln_b && dec->w_h2_t && dec->b_h2;
}

static int bk_ddim_decode_run(const bk_decoder *dec, const float *z, float *x, size_t M, size_t N, size_t S,
                              const float *temb, const float *coef, const float *clip, float *taps, int path);

int bk_ddim_decode_f32(const bk_decoder *dec, const float *z, float *x, size_t M, size_t N, size_t S,
                       const float *temb, const float *coef, const float *clip, float *taps, int path) {
    const double t0 = bk_prof_start();
    const int rc = bk_ddim_decode_run(dec, z, x, M, N, S, temb, coef, clip, taps, path);
    bk_prof_stop(BK_PROF_DECODE, t0);
    return rc;
}

static int bk_ddim_decode_run(const bk_decoder *dec, const float *z, float *x, size_t M, size_t N, size_t S,
                              const float *temb, const float *coef, const float *clip, float *taps, int path) {
    const int p = bk_resolve_path(path);
    size_t T, d, F, P, in_dim, hid, wide, s, r, i, k, f, tap_step;
    float *mem, *h, *u, *y, *eps;
    double *dmem, *base, *tpart, *acc;
    int rc = BK_OK;
    if (p < 0) return p;
    if (!bk_decoder_valid(dec) || !x || (dec->feat && !z) || (S && (!coef || (dec->time_dim && !temb))))
        return BK_ERR_ARG;
    T = M * N, d = dec->d, F = dec->n_freqs, P = BK_POSE * (2 * F + 1), in_dim = bk_decoder_in_dim(dec);
    hid = dec->hidden, wide = d > hid ? d : hid;
    wide = wide > BK_POSE ? wide : BK_POSE; /* acc holds T rows of d, of hid, then of 6 values */
    if (clip)
        for (k = 0; k < BK_POSE; ++k)
            if (!(clip[k] >= 0.0f)) return BK_ERR_ARG;
    if (T == 0 || S == 0) return BK_OK;
    tap_step = taps ? bk_tlayer_tap_floats(dec->layers, dec->n_layers, T) : 0;
    mem = (float *)malloc((T * d + T * P + 2 * T * hid + T * BK_POSE) * sizeof(float));
    dmem = (double *)malloc((T * d + d + T * wide) * sizeof(double));
    if (!mem || !dmem) {
        free(mem), free(dmem);
        return BK_ERR_NOMEM;
    }
    h = mem, u = h + T * d, y = u + T * P, eps = y + 2 * T * hid;
    base = dmem, tpart = base + T * d, acc = tpart + d;
    /* the step-invariant part of the input projection: b_in + W_z z_r + W_flag flag_r */
    for (r = 0; r < T; ++r) bk_from_float(dec->b_in, d, base + r * d);
    bk_gemm_acc(z, T, dec->feat, dec->feat, dec->w_in_t + (P + dec->time_dim) * d, d, base, d, p);
    if (dec->pivot_flag) {
        const float flag = 1.0f;
        for (r = 0; r < T; r += N) bk_gemm_acc(&flag, 1, 1, 1, dec->w_in_t + (in_dim - 1) * d, d, base + r * d, d, p);
    }
    for (s = 0; s < S && rc == BK_OK; ++s) {
        const float *c = coef + 4 * s;
        /* the time embedding's part (one row for all sequences: every row shares t_s) */
        memset(tpart, 0, d * sizeof(double));
        bk_gemm_acc(temb + s * dec->time_dim, 1, dec->time_dim, dec->time_dim, dec->w_in_t + P * d, d, tpart, d, p);
        for (r = 0; r < T; ++r) { /* u = [sin e, cos e, x] of every row, e = x_k * freqs_f */
            const float *xr = x + r * BK_POSE;
            float *ur = u + r * P;
            for (k = 0; k < BK_POSE; ++k)
                for (f = 0; f < F; ++f) {
                    const float e = xr[k] * dec->freqs[f];
                    ur[k * F + f] = sinf(e);
                    ur[BK_POSE * F + k * F + f] = cosf(e);
                }
            for (k = 0; k < BK_POSE; ++k) ur[2 * BK_POSE * F + k] = xr[k];
            for (i = 0; i < d; ++i) acc[r * d + i] = base[r * d + i] + tpart[i];
        }
        bk_gemm_acc(u, T, P, P, dec->w_in_t, d, acc, d, p);
        bk_to_float(acc, T * d, h);
        rc = bk_transformer_f32(dec->layers, dec->n_layers, h, M, N, taps ? taps + s * tap_step : NULL, p);
        if (rc != BK_OK) break;
        /* the head: Linear -> LayerNorm -> ReLU -> Linear (6) */
        for (r = 0; r < T; ++r) bk_from_float(dec->b_h1, hid, acc + r * hid);
        bk_gemm_acc(h, T, d, d, dec->w_h1_t, hid, acc, hid, p);
        bk_to_float(acc, T * hid, y);
        for (r = 0; r < T; ++r) {
            float *yr = y + T * hid + r * hid;
            bk_layernorm_row(y + r * hid, hid, dec->ln_g, dec->ln_b, dec->ln_eps, yr);
            for (i = 0; i < hid; ++i) yr[i] = yr[i] > 0.0f ? yr[i] : 0.0f;
            bk_from_float(dec->b_h2, BK_POSE, acc + r * BK_POSE);
        }
        bk_gemm_acc(y + T * hid, T, hid, hid, dec->w_h2_t, BK_POSE, acc, BK_POSE, p);
        bk_to_float(acc, T * BK_POSE, eps);
        /* DDIM (eta = 0): x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t) (or the head's x0, and eps = (x - sqrt(a_t) x0) /
         * sqrt(1 - a_t)); then x = sqrt(a_n) x0 + sqrt(1 - a_n) eps */
        for (i = 0; i < T * BK_POSE; ++i) {
            float x0;
            if (dec->predict_x0) {
                x0 = eps[i];
                eps[i] = (x[i] - c[1] * x0) / c[0];
            } else {
                x0 = (x[i] - c[0] * eps[i]) / c[1];
            }
            if (clip) {
                const float b = clip[i % BK_POSE];
                x0 = x0 < -b ? -b : (x0 > b ? b : x0);
            }
            x[i] = s + 1 < S ? c[2] * x0 + c[3] * eps[i] : x0;
        }
    }
    free(mem), free(dmem);
    return rc;
}

static int bk_dec_floats(int64_t off, size_t len, size_t nf, const float *f, const float **out) {
    if (off < 0 || (uint64_t)off > nf || len > nf - (size_t)off) return 0;
    *out = f + off;
    return 1;
}

int bk_decoder_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const bk_tlayer *layers,
                          size_t n_layers, bk_decoder *out) {
    const int64_t *t = table + 1;
    const float *eps = NULL;
    size_t d, F, td, feat, hid, in_dim;
    int ok = 1;
    if (!table || !f || !out || !layers || n_layers == 0 || n_table < 1 + BK_DEC_FIELDS ||
        table[0] != BK_DEC_FIELDS)
        return BK_ERR_ARG;
    if (t[BK_DEC_D] <= 0 || t[BK_DEC_FEAT] < 0 || t[BK_DEC_NFREQ] < 0 || t[BK_DEC_NFREQ] > 64 || t[BK_DEC_TDIM] < 0 ||
        t[BK_DEC_HID] <= 0 || (t[BK_DEC_PIVOT] != 0 && t[BK_DEC_PIVOT] != 1) ||
        (t[BK_DEC_PRED] != 0 && t[BK_DEC_PRED] != 1))
        return BK_ERR_ARG;
    memset(out, 0, sizeof(*out));
    d = (size_t)t[BK_DEC_D], feat = (size_t)t[BK_DEC_FEAT], F = (size_t)t[BK_DEC_NFREQ];
    td = (size_t)t[BK_DEC_TDIM], hid = (size_t)t[BK_DEC_HID];
    out->layers = layers, out->n_layers = n_layers, out->d = d, out->feat = feat, out->n_freqs = F;
    out->time_dim = td, out->hidden = hid, out->pivot_flag = (int)t[BK_DEC_PIVOT];
    out->predict_x0 = (int)t[BK_DEC_PRED];
    in_dim = bk_decoder_in_dim(out);
    ok &= bk_dec_floats(t[BK_DEC_FREQS], F, nf, f, &out->freqs);
    ok &= bk_dec_floats(t[BK_DEC_WIN], in_dim * d, nf, f, &out->w_in_t);
    ok &= bk_dec_floats(t[BK_DEC_BIN], d, nf, f, &out->b_in);
    ok &= bk_dec_floats(t[BK_DEC_WH1], d * hid, nf, f, &out->w_h1_t);
    ok &= bk_dec_floats(t[BK_DEC_BH1], hid, nf, f, &out->b_h1);
    ok &= bk_dec_floats(t[BK_DEC_LNG], hid, nf, f, &out->ln_g);
    ok &= bk_dec_floats(t[BK_DEC_LNB], hid, nf, f, &out->ln_b);
    ok &= bk_dec_floats(t[BK_DEC_LNEPS], 1, nf, f, &eps);
    ok &= bk_dec_floats(t[BK_DEC_WH2], hid * BK_POSE, nf, f, &out->w_h2_t);
    ok &= bk_dec_floats(t[BK_DEC_BH2], BK_POSE, nf, f, &out->b_h2);
    if (!ok) return BK_ERR_ARG;
    out->ln_eps = *eps;
    return bk_decoder_valid(out) ? BK_OK : BK_ERR_ARG;
}
