/* test_kernels.c - checks every dispatch path this CPU supports against naive integer references.
 * Exit status 0 when every check passes; prints one line per failed check and a summary. */
#include "bitkernels.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static uint64_t rng_state = 0x9E3779B97F4A7C15ULL;
static uint64_t rnd(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return rng_state;
}
static size_t rnd_in(size_t lo, size_t hi) { return lo + (size_t)(rnd() % (hi - lo + 1)); }
/* values in {-1.5, -0.0, 0.0, 0.5, 2.0, -3.0, ...}: signs with zeros of both signs (sign(0) = +1) */
static float rnd_val(void) {
    static const float vals[8] = {-1.5f, -0.0f, 0.0f, 0.5f, 2.0f, -3.0f, 1.0f, -0.25f};
    return vals[rnd() & 7];
}
static int sgn(float v) { return v < 0.0f ? -1 : 1; }

static int failures = 0, checks = 0;
#define CHECK(cond, ...)                                                                                              \
    do {                                                                                                              \
        ++checks;                                                                                                     \
        if (!(cond)) {                                                                                                \
            ++failures;                                                                                               \
            printf("FAIL %s:%d: ", __FILE__, __LINE__);                                                               \
            printf(__VA_ARGS__);                                                                                      \
            printf("\n");                                                                                             \
        }                                                                                                             \
    } while (0)

static int test_gemm(int path, int threads, int use_and, int planes) {
    const size_t M = rnd_in(1, 41), N = rnd_in(1, 45), K = rnd_in(1, 300);
    const size_t kw = bk_words(K), lda = kw + (rnd() & 1);
    float *x = malloc(sizeof(float) * planes * M * K), *w = malloc(sizeof(float) * N * K);
    float *scale = malloc(sizeof(float) * N), *bias = malloc(sizeof(float) * N), *fo = malloc(sizeof(float) * M * N);
    int32_t *io = malloc(sizeof(int32_t) * M * N), *ref = malloc(sizeof(int32_t) * M * N), *thr = malloc(4 * N);
    uint8_t *flip = malloc(N), *bo = calloc(M * bk_words(N) * 8, 1);
    uint64_t *a = calloc((size_t)planes * M * lda, 8), *wp = malloc(8 * bk_panel_words(N, kw));
    size_t i, j, k;
    int p, ok = 1;
    bk_gemm_desc d;
    for (i = 0; i < N * K; ++i) w[i] = rnd_val();
    if (use_and) {
        float *lev = malloc(sizeof(float) * M * K);
        for (i = 0; i < M * K; ++i) lev[i] = (float)(rnd() % (unsigned)(planes + 1));
        CHECK(bk_pack_levels_f32(lev, M, K, (ptrdiff_t)K, 1, planes, a, lda, M * lda) == BK_OK, "pack levels");
        for (i = 0; i < M; ++i)
            for (j = 0; j < N; ++j) {
                long s = 0;
                for (k = 0; k < K; ++k) s += (long)lev[i * K + k] * sgn(w[j * K + k]);
                ref[i * N + j] = (int32_t)s;
            }
        free(lev);
    } else {
        for (i = 0; i < M * K; ++i) x[i] = rnd_val();
        CHECK(bk_pack_rows_f32(x, M, K, (ptrdiff_t)K, 1, NULL, a, lda, path) == BK_OK, "pack rows");
        for (i = 0; i < M; ++i) {
            for (k = K; k < lda * 64; ++k) CHECK(!((a[i * lda + k / 64] >> (k % 64)) & 1), "padding bit set");
            for (j = 0; j < N; ++j) {
                long s = 0;
                for (k = 0; k < K; ++k) s += sgn(x[i * K + k]) * sgn(w[j * K + k]);
                ref[i * N + j] = (int32_t)s;
            }
        }
    }
    CHECK(bk_pack_panels_f32(w, N, K, (ptrdiff_t)K, 1, wp) == BK_OK, "pack panels");
    for (j = 0; j < N; ++j) {
        const int kind = (int)(rnd() % 4);
        scale[j] = kind == 0 ? -0.37f * (float)(1 + rnd() % 5) : (kind == 1 ? 0.0f : 0.013f * (float)(1 + rnd() % 97));
        bias[j] = ((float)(rnd() % 2001) - 1000.0f) * 0.0071f;
    }
    memset(&d, 0, sizeof(d));
    d.op = use_and ? BK_OP_AND : BK_OP_XOR;
    d.a = a;
    d.M = M;
    d.lda = lda;
    d.planes = planes;
    d.plane_stride = M * lda;
    d.w = wp;
    d.N = N;
    d.K = K;
    d.kw = kw;
    d.out_kind = BK_OUT_INT32;
    d.out = io;
    d.ldo = N;
    CHECK(bk_gemm(&d, path, threads) == BK_OK, "gemm int32");
    for (i = 0; i < M * N; ++i) ok &= io[i] == ref[i];
    CHECK(ok, "int32 path=%s thr=%d and=%d planes=%d M=%zu N=%zu K=%zu", bk_path_name(path), threads, use_and,
          planes, M, N, K);
    d.out_kind = BK_OUT_F32;
    d.scale = scale;
    d.bias = bias;
    d.out = fo;
    CHECK(bk_gemm(&d, path, threads) == BK_OK, "gemm f32");
    ok = 1;
    for (i = 0; i < M; ++i)
        for (j = 0; j < N; ++j) {
            float v = (float)ref[i * N + j] * scale[j];
            v = v + bias[j];
            ok &= memcmp(&v, &fo[i * N + j], sizeof(float)) == 0;
        }
    CHECK(ok, "f32 path=%s M=%zu N=%zu K=%zu", bk_path_name(path), M, N, K);
    /* threshold form: bits equal the sign decision of the F32 form */
    CHECK(bk_thresholds_from_affine(scale, bias, N, use_and ? K * (size_t)planes : K, thr, flip) == BK_OK, "thr");
    d.out_kind = BK_OUT_BITS;
    d.thr = thr;
    d.flip = flip;
    d.out = bo;
    d.ldo = bk_words(N) * 8;
    CHECK(bk_gemm(&d, path, threads) == BK_OK, "gemm bits");
    ok = 1;
    for (i = 0; i < M; ++i) {
        const uint64_t *row = (const uint64_t *)(const void *)(bo + i * d.ldo);
        for (j = 0; j < bk_words(N) * 64; ++j) {
            const int bit = (int)((row[j / 64] >> (j % 64)) & 1);
            const int want = j < N ? fo[i * N + j] < 0.0f : 0;
            ok &= bit == want;
        }
    }
    CHECK(ok, "bits path=%s M=%zu N=%zu K=%zu", bk_path_name(path), M, N, K);
    (void)p;
    free(x), free(w), free(scale), free(bias), free(fo), free(io), free(ref), free(thr), free(flip), free(bo);
    free(a), free(wp);
    return ok;
}

static void test_thresholds(void) {
    int trial;
    for (trial = 0; trial < 300; ++trial) {
        const size_t K = rnd_in(1, 700);
        float s = ((float)(rnd() % 2001) - 1000.0f) * (trial % 3 ? 1e-3f : 1e-7f), b;
        int32_t thr;
        uint8_t flip;
        int64_t acc;
        int ok = 1;
        if (trial % 17 == 0) s = 0.0f;
        b = ((float)(rnd() % 20001) - 10000.0f) * 1e-3f * (float)(1 + trial % 5);
        if (trial % 11 == 0) b = -s * (float)(int64_t)rnd_in(0, K); /* exact ties on a representable acc */
        bk_thresholds_from_affine(&s, &b, 1, K, &thr, &flip);
        for (acc = -(int64_t)K; acc <= (int64_t)K; ++acc) {
            float v = (float)acc * s;
            v = v + b;
            ok &= ((acc < thr) ^ flip) == (v < 0.0f);
        }
        CHECK(ok, "threshold s=%g b=%g K=%zu thr=%d flip=%d", (double)s, (double)b, K, thr, flip);
    }
}

static void test_conv(int path, int threads) {
    const size_t groups = (size_t)1 << (rnd() % 3), cin_g = rnd_in(1, 40), cout_g = 8 * rnd_in(1, 3);
    const size_t C = groups * cin_g, Cout = groups * cout_g, N = rnd_in(1, 2), H = rnd_in(1, 9), W = rnd_in(1, 17);
    const size_t kh = rnd_in(1, 3), kwd = rnd_in(1, 3), sh = rnd_in(1, 2), sw = rnd_in(1, 2);
    const size_t dh = rnd_in(1, 3), dw = rnd_in(1, 5), ph = rnd_in(0, 3), pw = rnd_in(0, 5);
    const size_t OH = bk_conv_out_dim(H, kh, sh, ph, dh), OW = bk_conv_out_dim(W, kwd, sw, pw, dw);
    float *x, *w, *scale, *bias, *fo;
    int32_t *io, *thr;
    uint8_t *flip;
    uint64_t *wp, *bo;
    size_t i, n, oh, ow, oc, c, a, b;
    int ok = 1;
    bk_conv_desc d;
    if (OH == 0 || OW == 0) return;
    x = malloc(sizeof(float) * N * H * W * C);
    w = malloc(sizeof(float) * Cout * cin_g * kh * kwd);
    scale = malloc(4 * Cout), bias = malloc(4 * Cout), thr = malloc(4 * Cout), flip = malloc(Cout);
    fo = malloc(4 * N * OH * OW * Cout), io = malloc(4 * N * OH * OW * Cout);
    bo = calloc(N * OH * OW * bk_words(Cout), 8);
    wp = malloc(8 * bk_conv_weight_words(Cout, cin_g, kh, kwd, groups));
    for (i = 0; i < N * H * W * C; ++i) x[i] = rnd_val();
    for (i = 0; i < Cout * cin_g * kh * kwd; ++i) w[i] = rnd_val();
    for (i = 0; i < Cout; ++i) {
        scale[i] = (i % 3 == 0 ? -0.05f : 0.021f) * (float)(1 + rnd() % 9);
        bias[i] = ((float)(rnd() % 201) - 100.0f) * 0.01f;
    }
    CHECK(bk_pack_conv_weights_f32(w, Cout, cin_g, kh, kwd, groups, wp, NULL) == BK_OK, "pack conv");
    memset(&d, 0, sizeof(d));
    d.x = x; /* NHWC */
    d.N = N, d.C = C, d.H = H, d.W = W;
    d.sn = (ptrdiff_t)(H * W * C), d.sh = (ptrdiff_t)(W * C), d.sw = (ptrdiff_t)C, d.sc = 1;
    if (rnd() & 1) { /* same data read as NCHW strides from a transposed copy */
        float *t = malloc(sizeof(float) * N * H * W * C);
        for (n = 0; n < N; ++n)
            for (c = 0; c < C; ++c)
                for (i = 0; i < H * W; ++i) t[(n * C + c) * H * W + i] = x[(n * H * W + i) * C + c];
        d.x = t;
        d.sn = (ptrdiff_t)(C * H * W), d.sc = (ptrdiff_t)(H * W), d.sh = (ptrdiff_t)W, d.sw = 1;
    }
    d.groups = groups, d.kh = kh, d.kw = kwd, d.stride_h = sh, d.stride_w = sw;
    d.pad_h = ph, d.pad_w = pw, d.dil_h = dh, d.dil_w = dw;
    d.w = wp;
    d.Cout = Cout;
    d.out_kind = BK_OUT_INT32;
    d.out = io;
    CHECK(bk_conv2d(&d, path, threads) == BK_OK, "conv int32");
    for (n = 0; n < N; ++n)
        for (oh = 0; oh < OH; ++oh)
            for (ow = 0; ow < OW; ++ow)
                for (oc = 0; oc < Cout; ++oc) {
                    const size_t g = oc / cout_g;
                    long s = 0;
                    for (c = 0; c < cin_g; ++c)
                        for (a = 0; a < kh; ++a)
                            for (b = 0; b < kwd; ++b) {
                                const long ih = (long)(oh * sh + a * dh) - (long)ph;
                                const long iw = (long)(ow * sw + b * dw) - (long)pw;
                                if (ih < 0 || iw < 0 || ih >= (long)H || iw >= (long)W) continue;
                                s += sgn(x[((n * H + (size_t)ih) * W + (size_t)iw) * C + g * cin_g + c]) *
                                     sgn(w[((oc * cin_g + c) * kh + a) * kwd + b]);
                            }
                    ok &= io[((n * OH + oh) * OW + ow) * Cout + oc] == (int32_t)s;
                }
    CHECK(ok, "conv path=%s thr=%d G=%zu cin_g=%zu cout_g=%zu HxW=%zux%zu k=%zux%zu s=%zu,%zu d=%zu,%zu p=%zu,%zu",
          bk_path_name(path), threads, groups, cin_g, cout_g, H, W, kh, kwd, sh, sw, dh, dw, ph, pw);
    d.out_kind = BK_OUT_F32, d.scale = scale, d.bias = bias, d.out = fo;
    CHECK(bk_conv2d(&d, path, threads) == BK_OK, "conv f32");
    ok = 1;
    for (i = 0; i < N * OH * OW * Cout; ++i) {
        float v = (float)io[i] * scale[i % Cout];
        v = v + bias[i % Cout];
        ok &= memcmp(&v, &fo[i], 4) == 0;
    }
    CHECK(ok, "conv f32 path=%s", bk_path_name(path));
    bk_thresholds_from_affine(scale, bias, Cout, kh * kwd * cin_g, thr, flip);
    d.out_kind = BK_OUT_BITS, d.thr = thr, d.flip = flip, d.out = bo;
    CHECK(bk_conv2d(&d, path, threads) == BK_OK, "conv bits");
    ok = 1;
    for (i = 0; i < N * OH * OW; ++i)
        for (oc = 0; oc < bk_words(Cout) * 64; ++oc) {
            const int bit = (int)((bo[i * bk_words(Cout) + oc / 64] >> (oc % 64)) & 1);
            ok &= bit == (oc < Cout ? fo[i * Cout + oc] < 0.0f : 0);
        }
    CHECK(ok, "conv bits path=%s", bk_path_name(path));
    if (d.x != x) free((void *)d.x);
    free(x), free(w), free(scale), free(bias), free(thr), free(flip), free(fo), free(io), free(bo), free(wp);
}

static void test_stream(int path) {
    uint64_t a[203], b[203], want = 0;
    size_t i;
    for (i = 0; i < 203; ++i) {
        a[i] = rnd();
        b[i] = rnd();
        want += (uint64_t)__builtin_popcountll(a[i] ^ b[i]);
    }
    CHECK(bk_stream_xor_popcount(a, b, 203, 3, path) == 3 * want, "stream path=%s", bk_path_name(path));
    {
        static const char *const variants[] = {"portable", "popcnt", "avx2-vpshufb", "avx2+popcnt", "avx512-vpopcntq",
                                               "neon-cnt"};
        size_t v;
        for (v = 0; v < sizeof(variants) / sizeof(variants[0]); ++v) {
            int ok;
            const uint64_t got = bk_stream_variant(variants[v], a, b, 203, 2, &ok);
            CHECK(!ok || got == 2 * want, "stream variant %s", variants[v]);
        }
    }
}

/* ---- whole transformer layers (bk_transformer_f32) against a naive float reference of the same math ---- */
typedef struct {
    float *wf; /* (N, K) float weights whose signs are the binary weight */
    uint64_t *panels;
    float *vec[8]; /* offset, scale, bias, bn_s, bn_t, gamma, slope, zeta */
} tl_lin;

static float *rnd_vec(size_t n, float lo, float hi) {
    float *v = malloc(sizeof(float) * n);
    size_t i;
    for (i = 0; i < n; ++i) v[i] = lo + (hi - lo) * (float)(rnd() % 10007) / 10006.0f;
    return v;
}

static void tl_lin_make(tl_lin *t, bk_block_linear *b, size_t N, size_t K, int with_bias) {
    t->wf = rnd_vec(N * K, -1.0f, 1.0f);
    t->panels = malloc(8 * bk_panel_words(N, bk_words(K)));
    bk_pack_panels_f32(t->wf, N, K, (ptrdiff_t)K, 1, t->panels);
    t->vec[0] = rnd_vec(K, -0.3f, 0.3f), t->vec[1] = rnd_vec(N, 0.01f, 0.2f);
    t->vec[2] = with_bias ? rnd_vec(N, -0.2f, 0.2f) : NULL;
    t->vec[3] = rnd_vec(N, 0.5f, 1.5f), t->vec[4] = rnd_vec(N, -0.3f, 0.3f), t->vec[5] = rnd_vec(N, -0.2f, 0.2f);
    t->vec[6] = rnd_vec(N, 0.05f, 0.5f), t->vec[7] = rnd_vec(N, -0.2f, 0.2f);
    memset(b, 0, sizeof(*b));
    b->w = t->panels, b->N = N, b->K = K, b->offset = t->vec[0], b->scale = t->vec[1], b->bias = t->vec[2];
    b->bn_s = t->vec[3], b->bn_t = t->vec[4], b->gamma = t->vec[5], b->slope = t->vec[6], b->zeta = t->vec[7];
}

static void tl_lin_free(tl_lin *t) {
    int i;
    free(t->wf), free(t->panels);
    for (i = 0; i < 8; ++i) free(t->vec[i]);
}

static float ref_rprelu(float t, float g, float s, float z) {
    const float u = t - g;
    return (u >= 0.0f ? u : s * u) + z;
}

/* out = RPReLU(BN(Lin x) + res[j mod P]) from float weights: the integer dot product by +-1 products */
static void ref_block_linear(const tl_lin *t, const bk_block_linear *b, const float *x, size_t M, const float *res,
                             size_t P, float *out) {
    size_t i, j, k;
    for (i = 0; i < M; ++i)
        for (j = 0; j < b->N; ++j) {
            long acc = 0;
            float y, a;
            for (k = 0; k < b->K; ++k) acc += sgn(x[i * b->K + k] - b->offset[k]) * sgn(t->wf[j * b->K + k]);
            y = (float)acc * b->scale[j];
            if (b->bias) y = y + b->bias[j];
            a = y * b->bn_s[j];
            a = a + b->bn_t[j];
            a = a + res[i * P + j % P];
            out[i * b->N + j] = ref_rprelu(a, b->gamma[j], b->slope[j], b->zeta[j]);
        }
}

/* c (Bs L, d) = the binary self-attention of l on n (Bs sequences of L rows), q, k, v kept for the context */
static void ref_attention(const bk_tlayer *l, tl_lin *lins, const float *n, size_t Bs, size_t L, float *c) {
    const size_t T = Bs * L, d = l->d, dh = d / l->heads;
    float *q = malloc(4 * T * d), *k = malloc(4 * T * d), *v = malloc(4 * T * d);
    const float sq = (float)sqrt((double)dh);
    size_t b, hd, i, j, e;
    ref_block_linear(&lins[0], &l->q, n, T, n, d, q);
    ref_block_linear(&lins[1], &l->k, n, T, n, d, k);
    ref_block_linear(&lins[2], &l->v, n, T, n, d, v);
    for (b = 0; b < Bs; ++b)
        for (hd = 0; hd < l->heads; ++hd)
            for (i = 0; i < L; ++i) {
                float p[16], mx, sum = 0.0f;
                for (j = 0; j < L; ++j) {
                    long s = 0;
                    for (e = 0; e < dh; ++e) {
                        const size_t qi = (b * L + i) * d + hd * dh + e, ki = (b * L + j) * d + hd * dh + e;
                        s += sgn(q[qi] - l->thr_q[qi % d]) * sgn(k[ki] - l->thr_k[ki % d]);
                    }
                    p[j] = (float)s / sq;
                }
                mx = p[0];
                for (j = 1; j < L; ++j) mx = p[j] > mx ? p[j] : mx;
                for (j = 0; j < L; ++j) sum = sum + (p[j] = expf(p[j] - mx));
                for (j = 0; j < L; ++j) {
                    float w = l->level_mult * (p[j] / sum);
                    w = w / l->level_alpha[hd];
                    w = nearbyintf(w + l->level_zp[hd]);
                    p[j] = w < 0.0f ? 0.0f : (w > (float)l->planes ? (float)l->planes : w);
                }
                for (e = 0; e < dh; ++e) {
                    long s = 0;
                    for (j = 0; j < L; ++j) {
                        const size_t vi = (b * L + j) * d + hd * dh + e;
                        s += (long)p[j] * sgn(v[vi] - l->thr_v[vi % d]);
                    }
                    c[(b * L + i) * d + hd * dh + e] = (float)s * l->level_alpha[hd];
                }
            }
    for (e = 0; e < T * d; ++e) {
        float t = c[e] * l->ctx_s[e % d];
        t = t + l->ctx_t[e % d];
        t = ((t + q[e]) + k[e]) + v[e];
        c[e] = ref_rprelu(t, l->ctx_gamma[e % d], l->ctx_slope[e % d], l->ctx_zeta[e % d]);
    }
    free(q), free(k), free(v);
}

/* x (T, d) += LS(RPReLU(BN(Lin_o c) + c)) */
static void ref_projection(const bk_tlayer *l, tl_lin *lins, const float *c, size_t T, float *x) {
    const size_t d = l->d;
    float *o = malloc(4 * T * d);
    size_t e;
    ref_block_linear(&lins[3], &l->o, c, T, c, d, o);
    for (e = 0; e < T * d; ++e) {
        float y = o[e];
        if (l->ls_attn_s) y = y * l->ls_attn_s[e % d], y = y + l->ls_attn_m[e % d];
        x[e] = x[e] + y;
    }
    free(o);
}

/* y (T, d) = LS(RPReLU(BN(fc2 h) + mean_r(h))), h = RPReLU(BN(fc1 n) + repeat_r(n)) */
static void ref_mlp(const bk_tlayer *l, tl_lin *lins, const float *n, size_t T, float *y) {
    const size_t d = l->d, F = l->ffn, r = F / d;
    float *h = malloc(4 * T * F), *pool = calloc(T * d, 4);
    size_t i, j, u, e;
    ref_block_linear(&lins[4], &l->fc1, n, T, n, d, h);
    for (i = 0; i < T; ++i)
        for (j = 0; j < d; ++j) {
            float s = h[i * F + j * r];
            for (u = 1; u < r; ++u) s = s + h[i * F + j * r + u];
            pool[i * d + j] = s / (float)r;
        }
    ref_block_linear(&lins[5], &l->fc2, h, T, pool, d, y);
    for (e = 0; e < T * d && l->ls_mlp_s; ++e) y[e] = y[e] * l->ls_mlp_s[e % d], y[e] = y[e] + l->ls_mlp_m[e % d];
    free(h), free(pool);
}

static void ref_affine(const float *x, size_t T, size_t d, const float *s, const float *t, float *out) {
    size_t e;
    for (e = 0; e < T * d; ++e) out[e] = x[e] * s[e % d], out[e] = out[e] + t[e % d];
}

static void ref_transformer(const bk_tlayer *l, tl_lin *lins, float *x, size_t B, size_t L) {
    const size_t T = B * L, d = l->d;
    float *n = malloc(4 * T * d), *c = malloc(4 * T * d), *y = malloc(4 * T * d);
    size_t e;
    ref_affine(x, T, d, l->n1_s, l->n1_t, n);
    ref_attention(l, lins, n, B, L, c);
    ref_projection(l, lins, c, T, x);
    ref_affine(x, T, d, l->n2_s, l->n2_t, n);
    ref_mlp(l, lins, n, T, y);
    for (e = 0; e < T * d; ++e) x[e] = x[e] + y[e];
    free(n), free(c), free(y);
}

/* BHViT's MSMHA block, written from the math of bitkernels.h (grid (B, H, W, d) row-major tokens) */
static void ref_msmha(const bk_msmha *m, tl_lin *lins, float *x, size_t B) {
    const bk_tlayer *l = &m->t;
    const size_t d = l->d, H = m->H, W = m->W, wh = m->wh, ww = m->ww, gh = H / wh, gw = W / ww, nw = gh * gw;
    const size_t L = wh * ww + nw, T = B * H * W, R = (m->shift_taps - 1) / 2;
    float *n = malloc(4 * T * d), *seq = malloc(4 * B * nw * L * d), *c = malloc(4 * B * nw * L * d);
    float *glob = malloc(4 * B * nw * d), *g = malloc(4 * B * nw * d), *mm = malloc(4 * T * d), *y = malloc(4 * T * d);
    size_t b, wy, wx, a, j, ch, i, t;
    ref_affine(x, T, d, l->n1_s, l->n1_t, n);
    for (b = 0; b < B; ++b)
        for (wy = 0; wy < gh; ++wy)
            for (wx = 0; wx < gw; ++wx)
                for (ch = 0; ch < d; ++ch) {
                    float mx = -INFINITY, s = 0.0f, one_a = 1.0f - m->a1[ch];
                    for (a = 0; a < wh; ++a)
                        for (j = 0; j < ww; ++j) {
                            const float v = n[((b * H + wy * wh + a) * W + wx * ww + j) * d + ch];
                            mx = v > mx ? v : mx;
                            s = s + v;
                        }
                    glob[(b * nw + wy * gw + wx) * d + ch] = m->a1[ch] * mx + one_a * (s / (float)(wh * ww));
                }
    for (b = 0; b < B; ++b)
        for (wy = 0; wy < gh; ++wy)
            for (wx = 0; wx < gw; ++wx) {
                const size_t s0 = (b * nw + wy * gw + wx) * L;
                for (i = 0; i < L; ++i) {
                    const float *src = i < wh * ww ? n + ((b * H + wy * wh + i / ww) * W + wx * ww + i % ww) * d
                                                   : glob + (b * nw + i - wh * ww) * d;
                    double mean = 0.0, var = 0.0;
                    float rstd, sh;
                    for (ch = 0; ch < d; ++ch) mean += src[ch];
                    mean /= (double)d;
                    for (ch = 0; ch < d; ++ch) var += (src[ch] - mean) * (src[ch] - mean);
                    rstd = (float)(1.0 / sqrt(var / (double)d + (double)m->ln_eps));
                    sh = -rstd * (float)mean;
                    for (ch = 0; ch < d; ++ch) {
                        float v = src[ch] * rstd + sh;
                        seq[(s0 + i) * d + ch] = v * m->ln_g[ch] + m->ln_b[ch];
                    }
                }
            }
    ref_attention(l, lins, seq, B * nw, L, c);
    for (b = 0; b < B; ++b)
        for (i = 0; i < nw; ++i)
            for (ch = 0; ch < d; ++ch) {
                float s = 0.0f;
                for (j = 0; j < nw; ++j) s = s + c[((b * nw + j) * L + wh * ww + i) * d + ch];
                g[(b * nw + i) * d + ch] = s / (float)nw;
            }
    for (b = 0; b < B; ++b)
        for (i = 0; i < H; ++i)
            for (j = 0; j < W; ++j)
                for (ch = 0; ch < d; ++ch) { /* integer window ratios: nearest = floor division */
                    const size_t win = (i / wh) * gw + j / ww, pos = (i % wh) * ww + j % ww;
                    const float loc = c[((b * nw + win) * L + pos) * d + ch], gv = g[(b * nw + win) * d + ch];
                    const float one_p = 1.0f - m->parm[ch];
                    mm[((b * H + i) * W + j) * d + ch] = m->parm[ch] * loc + one_p * gv;
                }
    ref_projection(l, lins, mm, T, x);
    ref_affine(x, T, d, l->n2_s, l->n2_t, n);
    ref_mlp(l, lins, n, T, y);
    for (b = 0; b < B; ++b)
        for (i = 0; i < H; ++i)
            for (j = 0; j < W; ++j)
                for (ch = 0; ch < d; ++ch) {
                    const size_t e = ((b * H + i) * W + j) * d + ch;
                    float acc = 0.0f, v = x[e] + y[e];
                    if (m->shift_taps) {
                        for (t = 0; t < m->shift_taps; ++t)
                            acc = acc + m->shift_w[ch * m->shift_taps + t] *
                                            n[((b * H + i) * W + (j + W + t - R) % W) * d + ch];
                        v = v + (acc + m->shift_b[ch]);
                    }
                    x[e] = v;
                }
    free(n), free(seq), free(c), free(glob), free(g), free(mm), free(y);
}

/* a random layer: vecs[0..15] and lins[0..5] are allocated for it */
static void make_layer(bk_tlayer *l, tl_lin *lins, float **vecs, size_t d, size_t heads, size_t F, int two_bit,
                       int with_ls) {
    memset(l, 0, sizeof(*l));
    l->d = d, l->heads = heads, l->ffn = F, l->planes = two_bit ? 3 : 1, l->level_mult = two_bit ? 3.0f : 1.0f;
    vecs[0] = rnd_vec(d, 0.5f, 1.5f), vecs[1] = rnd_vec(d, -0.3f, 0.3f);
    vecs[2] = rnd_vec(d, 0.5f, 1.5f), vecs[3] = rnd_vec(d, -0.3f, 0.3f);
    vecs[4] = rnd_vec(d, -0.3f, 0.3f), vecs[5] = rnd_vec(d, -0.3f, 0.3f), vecs[6] = rnd_vec(d, -0.3f, 0.3f);
    /* 1-bit: alpha near the softmax values so that both levels occur; 2-bit: steps of ~1/3 */
    vecs[7] = two_bit ? rnd_vec(heads, 0.2f, 0.6f) : rnd_vec(heads, 0.3f, 0.9f);
    vecs[8] = two_bit ? rnd_vec(heads, -0.5f, 0.5f) : rnd_vec(heads, 0.0f, 0.0f);
    vecs[9] = rnd_vec(d, 0.5f, 1.5f), vecs[10] = rnd_vec(d, -0.3f, 0.3f);
    vecs[11] = rnd_vec(d, -0.2f, 0.2f), vecs[12] = rnd_vec(d, 0.05f, 0.5f), vecs[13] = rnd_vec(d, -0.2f, 0.2f);
    vecs[14] = rnd_vec(d, 0.05f, 0.2f), vecs[15] = rnd_vec(d, -0.1f, 0.1f);
    l->n1_s = vecs[0], l->n1_t = vecs[1], l->n2_s = vecs[2], l->n2_t = vecs[3];
    l->thr_q = vecs[4], l->thr_k = vecs[5], l->thr_v = vecs[6];
    l->level_alpha = vecs[7], l->level_zp = vecs[8];
    l->ctx_s = vecs[9], l->ctx_t = vecs[10];
    l->ctx_gamma = vecs[11], l->ctx_slope = vecs[12], l->ctx_zeta = vecs[13];
    if (with_ls) {
        l->ls_attn_s = vecs[14], l->ls_attn_m = vecs[15];
        l->ls_mlp_s = vecs[15], l->ls_mlp_m = vecs[14];
    }
    tl_lin_make(&lins[0], &l->q, d, d, 1);
    tl_lin_make(&lins[1], &l->k, d, d, 0);
    tl_lin_make(&lins[2], &l->v, d, d, 1);
    tl_lin_make(&lins[3], &l->o, d, d, 1);
    tl_lin_make(&lins[4], &l->fc1, F, d, 1);
    tl_lin_make(&lins[5], &l->fc2, d, F, 1);
}

static void test_msmha(int path) {
    enum { NB = 2 };
    static const size_t geoms[4][4] = {{2, 8, 2, 4}, {1, 4, 1, 4}, {4, 6, 2, 3}, {2, 4, 1, 2}}; /* H, W, wh, ww */
    const size_t *gm = geoms[rnd() % 4];
    const size_t heads = rnd_in(1, 3), dh = rnd_in(3, 20), d = heads * dh, F = d * rnd_in(1, 2), B = rnd_in(1, 3);
    const size_t T = B * gm[0] * gm[1], taps_n = (size_t)(1 + 2 * (rnd() % 3)); /* 1, 3 or 5 shift taps */
    const int two_bit = (int)(rnd() & 1), with_shift = (int)(rnd() % 3 != 0);
    bk_msmha blocks[NB];
    tl_lin lins[NB][6];
    float *vecs[NB][22], *x = rnd_vec(T * d, -2.0f, 2.0f), *xr = malloc(4 * T * d), eps = 1e-5f;
    float *taps;
    size_t bi, i, n_taps;
    int ok = 1;
    memcpy(xr, x, 4 * T * d);
    for (bi = 0; bi < NB; ++bi) {
        bk_msmha *m = &blocks[bi];
        memset(m, 0, sizeof(*m));
        make_layer(&m->t, lins[bi], vecs[bi], d, heads, F, two_bit, 1);
        m->H = gm[0], m->W = gm[1], m->wh = gm[2], m->ww = gm[3];
        vecs[bi][16] = rnd_vec(d, 0.0f, 1.0f), vecs[bi][17] = rnd_vec(d, 0.5f, 1.5f);
        vecs[bi][18] = rnd_vec(d, -0.3f, 0.3f), vecs[bi][19] = rnd_vec(d, 0.0f, 1.0f);
        vecs[bi][20] = rnd_vec(d * taps_n, -0.5f, 0.5f), vecs[bi][21] = rnd_vec(d, -0.1f, 0.1f);
        m->a1 = vecs[bi][16], m->ln_g = vecs[bi][17], m->ln_b = vecs[bi][18], m->parm = vecs[bi][19], m->ln_eps = eps;
        if (with_shift) m->shift_taps = taps_n, m->shift_w = vecs[bi][20], m->shift_b = vecs[bi][21];
    }
    n_taps = bk_msmha_tap_floats(blocks, NB, B);
    taps = malloc(4 * n_taps);
    CHECK(bk_msmha_f32(blocks, NB, x, B, taps, path) == BK_OK, "msmha run path=%s", bk_path_name(path));
    for (bi = 0; bi < NB; ++bi) ref_msmha(&blocks[bi], lins[bi], xr, B);
    for (i = 0; i < T * d; ++i) ok &= memcmp(&x[i], &xr[i], 4) == 0; /* bit-equal: same ops, same order */
    CHECK(ok, "msmha path=%s B=%zu grid=%zux%zu window=%zux%zu d=%zu heads=%zu F=%zu planes=%d shift=%zu: differs "
              "from the reference", bk_path_name(path), B, gm[0], gm[1], gm[2], gm[3], d, heads, F,
          blocks[0].t.planes, blocks[0].shift_taps);
    blocks[1].H = gm[0] + 1; /* blocks of one call share the grid */
    CHECK(bk_msmha_f32(blocks, NB, x, B, NULL, path) == BK_ERR_ARG, "msmha: a grid change accepted");
    for (bi = 0; bi < NB; ++bi) {
        for (i = 0; i < 22; ++i) free(vecs[bi][i]);
        for (i = 0; i < 6; ++i) tl_lin_free(&lins[bi][i]);
    }
    free(x), free(xr), free(taps);
}

static void test_transformer(int path) {
    enum { NL = 2 };
    static const size_t ratios[5] = {1, 2, 3, 4, 8}; /* MLP width / d: the pooled ratios 2, 4, 8 have own loops */
    const size_t heads = rnd_in(1, 4), dh = rnd_in(3, 70), d = heads * dh, F = d * ratios[rnd() % 5];
    const size_t B = rnd_in(1, 3), L = rnd_in(1, 12), T = B * L;
    const int two_bit = (int)(rnd() & 1), with_ls = (int)(rnd() & 1);
    bk_tlayer layers[NL];
    tl_lin lins[NL][6];
    float *vecs[NL][16], *x = rnd_vec(T * d, -2.0f, 2.0f), *xr = malloc(4 * T * d);
    float *taps = malloc(4 * NL * T * (3 * d + F));
    size_t li, i;
    int ok = 1;
    memcpy(xr, x, 4 * T * d);
    for (li = 0; li < NL; ++li) make_layer(&layers[li], lins[li], vecs[li], d, heads, F, two_bit, with_ls);
    CHECK(bk_transformer_f32(layers, NL, x, B, L, taps, path) == BK_OK, "transformer run path=%s", bk_path_name(path));
    for (li = 0; li < NL; ++li) {
        /* the taps hold the inputs of the layer's binary linears: the first is norm1 of the layer's input */
        const float *tap = taps + bk_tlayer_tap_floats(layers, li, T);
        for (i = 0; i < T * d; ++i) {
            float nv = xr[i] * layers[li].n1_s[i % d];
            nv = nv + layers[li].n1_t[i % d];
            ok &= memcmp(&nv, &tap[i], 4) == 0;
        }
        ref_transformer(&layers[li], lins[li], xr, B, L);
    }
    for (i = 0; i < T * d; ++i) ok &= memcmp(&x[i], &xr[i], 4) == 0;
    CHECK(ok, "transformer path=%s B=%zu L=%zu d=%zu heads=%zu F=%zu planes=%d ls=%d: not bit-equal to the reference",
          bk_path_name(path), B, L, d, heads, F, layers[0].planes, with_ls);
    /* the flat description (what the Python binding passes) gives the same layers and results */
    {
        const size_t nt = 2 + NL * BK_TL_FIELDS;
        int64_t *table = malloc(8 * nt);
        size_t nf = 0, nw = 0, got = 0, vi;
        float *fb = malloc(4 * NL * (16 * d + 6 * 8 * F + 2 * heads + 64)), *xt = malloc(4 * T * d);
        uint64_t *wb = malloc(8 * NL * 6 * bk_panel_words(F, bk_words(F)));
        bk_tlayer parsed[NL];
#define PUT(ptr, len) ((ptr) ? (memcpy(fb + nf, (ptr), 4 * (len)), nf += (len), (int64_t)(nf - (len))) : (int64_t)-1)
        table[0] = NL, table[1] = BK_TL_FIELDS;
        for (li = 0; li < NL; ++li) {
            const bk_tlayer *l = &layers[li];
            int64_t *t = table + 2 + li * BK_TL_FIELDS;
            const bk_block_linear *lin[6];
            t[BK_TL_D] = (int64_t)d, t[BK_TL_HEADS] = (int64_t)heads, t[BK_TL_FFN] = (int64_t)F;
            t[BK_TL_PLANES] = l->planes, t[BK_TL_MULT] = (int64_t)l->level_mult;
            t[BK_TL_N1S] = PUT(l->n1_s, d), t[BK_TL_N1T] = PUT(l->n1_t, d);
            t[BK_TL_N2S] = PUT(l->n2_s, d), t[BK_TL_N2T] = PUT(l->n2_t, d);
            t[BK_TL_THRQ] = PUT(l->thr_q, d), t[BK_TL_THRK] = PUT(l->thr_k, d), t[BK_TL_THRV] = PUT(l->thr_v, d);
            t[BK_TL_ALPHA] = PUT(l->level_alpha, heads), t[BK_TL_ZP] = PUT(l->level_zp, heads);
            t[BK_TL_CS] = PUT(l->ctx_s, d), t[BK_TL_CT] = PUT(l->ctx_t, d), t[BK_TL_CG] = PUT(l->ctx_gamma, d);
            t[BK_TL_CSL] = PUT(l->ctx_slope, d), t[BK_TL_CZ] = PUT(l->ctx_zeta, d);
            t[BK_TL_LSAS] = PUT(l->ls_attn_s, d), t[BK_TL_LSAM] = PUT(l->ls_attn_m, d);
            t[BK_TL_LSMS] = PUT(l->ls_mlp_s, d), t[BK_TL_LSMM] = PUT(l->ls_mlp_m, d);
            lin[0] = &l->q, lin[1] = &l->k, lin[2] = &l->v, lin[3] = &l->o, lin[4] = &l->fc1, lin[5] = &l->fc2;
            for (vi = 0; vi < 6; ++vi) {
                const bk_block_linear *b = lin[vi];
                int64_t *e = t + BK_TL_LIN + vi * BK_LIN_FIELDS;
                const size_t n_words = bk_panel_words(b->N, bk_words(b->K));
                memcpy(wb + nw, b->w, 8 * n_words);
                e[BK_LIN_W] = (int64_t)nw, nw += n_words;
                e[BK_LIN_OFFSET] = PUT(b->offset, b->K), e[BK_LIN_SCALE] = PUT(b->scale, b->N);
                e[BK_LIN_BIAS] = PUT(b->bias, b->N), e[BK_LIN_BNS] = PUT(b->bn_s, b->N);
                e[BK_LIN_BNT] = PUT(b->bn_t, b->N), e[BK_LIN_GAMMA] = PUT(b->gamma, b->N);
                e[BK_LIN_SLOPE] = PUT(b->slope, b->N), e[BK_LIN_ZETA] = PUT(b->zeta, b->N);
            }
        }
#undef PUT
        CHECK(bk_tlayers_from_table(table, nt, fb, nf, wb, nw, parsed, NL, &got) == BK_OK && got == NL, "table");
        memcpy(xt, xr, 4 * T * d); /* any input: compare the parsed layers with the direct ones */
        CHECK(bk_transformer_f32(parsed, NL, xt, B, L, NULL, path) == BK_OK, "table run");
        CHECK(bk_transformer_f32(layers, NL, xr, B, L, NULL, path) == BK_OK, "direct run");
        CHECK(memcmp(xt, xr, 4 * T * d) == 0, "table layers differ from the direct ones path=%s", bk_path_name(path));
        CHECK(bk_tlayers_from_table(table, nt, fb, nf - 1, wb, nw, parsed, NL, &got) == BK_ERR_ARG,
              "a short float blob accepted");
        CHECK(bk_tlayers_from_table(table, nt, fb, nf, wb, nw - 1, parsed, NL, &got) == BK_ERR_ARG,
              "a short weight blob accepted");
        table[2 + BK_TL_N1S] = -1;
        CHECK(bk_tlayers_from_table(table, nt, fb, nf, wb, nw, parsed, NL, &got) == BK_ERR_ARG, "NULL norm accepted");
        free(table), free(fb), free(wb), free(xt);
    }
    for (li = 0; li < NL; ++li) {
        for (i = 0; i < 16; ++i) free(vecs[li][i]);
        for (i = 0; i < 6; ++i) tl_lin_free(&lins[li][i]);
    }
    free(x), free(xr), free(taps);
}

/* BHViT's MSGDC block from its math (bitkernels.h): naive dilated grouped conv of the +-1 signs, zero rows in H */
static void test_msgdc(int path) {
    enum { NB = 2 };
    static const size_t geoms[3][2] = {{8, 32}, {4, 16}, {3, 7}};
    const size_t *gm = geoms[rnd() % 3];
    const size_t H = gm[0], W = gm[1], groups = (size_t)1 << (rnd() % 3), d = groups * rnd_in(1, 6);
    const size_t F = d * rnd_in(1, 3), B = rnd_in(1, 2), T = B * H * W, n_dil = rnd_in(1, 3);
    const size_t taps_n = (rnd() % 3 == 0) ? 0 : (size_t)(1 + 2 * (rnd() % 3)), cin_g = d / groups;
    static const size_t dils[3] = {1, 3, 2};
    bk_msgdc blocks[NB];
    tl_lin lins[NB][6];
    float *vecs[NB][40], *convf[NB][3];
    float *x = rnd_vec(T * d, -2.0f, 2.0f), *xr = malloc(4 * T * d), *taps;
    size_t bi, i, k;
    int ok = 1;
    memcpy(xr, x, 4 * T * d);
    for (bi = 0; bi < NB; ++bi) {
        bk_msgdc *g = &blocks[bi];
        bk_tlayer tmp;
        size_t v = 0;
        memset(g, 0, sizeof(*g));
        g->d = d, g->H = H, g->W = W, g->groups = groups, g->n_dil = n_dil;
        /* the MLP as make_layer builds it (its other fields unused here) */
        make_layer(&tmp, lins[bi], vecs[bi], d, 1, F, 0, (int)(rnd() & 1));
        g->fc1 = tmp.fc1, g->fc2 = tmp.fc2, g->ls_mlp_s = tmp.ls_mlp_s, g->ls_mlp_m = tmp.ls_mlp_m;
        v = 16;
        g->n1_s = vecs[bi][v] = rnd_vec(d, 0.5f, 1.5f), ++v;
        g->n1_t = vecs[bi][v] = rnd_vec(d, -0.3f, 0.3f), ++v;
        g->thr = vecs[bi][v] = rnd_vec(d, -0.3f, 0.3f), ++v;
        g->mn_s = vecs[bi][v] = rnd_vec(d, 0.5f, 1.5f), ++v;
        g->mn_t = vecs[bi][v] = rnd_vec(d, -0.3f, 0.3f), ++v;
        g->n2_s = vecs[bi][v] = rnd_vec(d, 0.5f, 1.5f), ++v;
        g->n2_t = vecs[bi][v] = rnd_vec(d, -0.3f, 0.3f), ++v;
        vecs[bi][v++] = rnd_vec(d * (taps_n ? taps_n : 1), -0.5f, 0.5f);
        vecs[bi][v++] = rnd_vec(d, -0.1f, 0.1f);
        if (taps_n) g->shift_taps = taps_n, g->shift_w = vecs[bi][v - 2], g->shift_b = vecs[bi][v - 1];
        for (k = 0; k < n_dil; ++k) {
            uint64_t *wp = malloc(8 * bk_conv_weight_words(d, cin_g, 3, 3, groups));
            convf[bi][k] = rnd_vec(d * cin_g * 9, -1.0f, 1.0f);
            CHECK(bk_pack_conv_weights_f32(convf[bi][k], d, cin_g, 3, 3, groups, wp, NULL) == BK_OK, "pack conv");
            g->dil[k] = dils[k] < W ? dils[k] : 1, g->conv_w[k] = wp;
            g->conv_scale[k] = vecs[bi][v] = rnd_vec(d, 0.01f, 0.2f), ++v;
            g->conv_bias[k] = vecs[bi][v] = k == 1 ? NULL : rnd_vec(d, -0.2f, 0.2f), ++v;
            g->gamma[k] = vecs[bi][v] = rnd_vec(d, -0.2f, 0.2f), ++v;
            g->slope[k] = vecs[bi][v] = rnd_vec(d, 0.05f, 0.5f), ++v;
            g->zeta[k] = vecs[bi][v] = rnd_vec(d, -0.2f, 0.2f), ++v;
        }
        for (; v < 40; ++v) vecs[bi][v] = NULL;
    }
    taps = malloc(4 * bk_msgdc_tap_floats(blocks, NB, B));
    CHECK(bk_msgdc_f32(blocks, NB, x, B, taps, path) == BK_OK, "msgdc run path=%s", bk_path_name(path));
    for (bi = 0; bi < NB; ++bi) {
        const bk_msgdc *g = &blocks[bi];
        const size_t R = g->shift_taps ? (g->shift_taps - 1) / 2 : 0;
        float *n = malloc(4 * T * d), *tot = malloc(4 * T * d), *y = malloc(4 * T * d);
        bk_tlayer tmp;
        size_t b, r, j, c, t;
        memset(&tmp, 0, sizeof(tmp));
        tmp.d = d, tmp.ffn = F, tmp.fc1 = g->fc1, tmp.fc2 = g->fc2;
        tmp.ls_mlp_s = g->ls_mlp_s, tmp.ls_mlp_m = g->ls_mlp_m;
        ref_affine(xr, T, d, g->n1_s, g->n1_t, n);
        for (k = 0; k < g->n_dil; ++k) {
            const long dl = (long)g->dil[k];
            for (b = 0; b < B; ++b)
                for (r = 0; r < H; ++r)
                    for (j = 0; j < W; ++j)
                        for (c = 0; c < d; ++c) {
                            const size_t grp = c / cin_g;
                            long acc = 0;
                            float yv, u, a;
                            size_t ci, ki, kj;
                            for (ci = 0; ci < cin_g; ++ci)
                                for (ki = 0; ki < 3; ++ki)
                                    for (kj = 0; kj < 3; ++kj) {
                                        const long rr = (long)r + ((long)ki - 1) * dl;
                                        const long jc = (long)j + ((long)kj - 1) * dl + 4 * (long)W;
                                        const size_t jj = (size_t)(jc % (long)W); /* circular in W */
                                        const size_t ch = grp * cin_g + ci;
                                        if (rr < 0 || rr >= (long)H) continue; /* zero elevation padding */
                                        acc += sgn(n[((b * H + (size_t)rr) * W + jj) * d + ch] - g->thr[ch]) *
                                               sgn(convf[bi][k][((c * cin_g + ci) * 3 + ki) * 3 + kj]);
                                    }
                            yv = (float)acc * g->conv_scale[k][c];
                            if (g->conv_bias[k]) yv = yv + g->conv_bias[k][c];
                            u = yv - g->gamma[k][c];
                            a = (u >= 0.0f ? u : g->slope[k][c] * u) + g->zeta[k][c];
                            tot[((b * H + r) * W + j) * d + c] = k == 0 ? a : tot[((b * H + r) * W + j) * d + c] + a;
                        }
        }
        for (i = 0; i < T * d; ++i) {
            float v = tot[i] * g->mn_s[i % d];
            v = v + g->mn_t[i % d];
            xr[i] = xr[i] + v;
        }
        ref_affine(xr, T, d, g->n2_s, g->n2_t, n);
        ref_mlp(&tmp, lins[bi], n, T, y);
        for (b = 0; b < B; ++b)
            for (r = 0; r < H; ++r)
                for (j = 0; j < W; ++j)
                    for (c = 0; c < d; ++c) {
                        const size_t e = ((b * H + r) * W + j) * d + c;
                        float acc = 0.0f, v = xr[e] + y[e];
                        if (g->shift_taps) {
                            for (t = 0; t < g->shift_taps; ++t)
                                acc = acc + g->shift_w[c * g->shift_taps + t] *
                                                n[((b * H + r) * W + (j + W + t - R) % W) * d + c];
                            v = v + (acc + g->shift_b[c]);
                        }
                        xr[e] = v;
                    }
        free(n), free(tot), free(y);
    }
    for (i = 0; i < T * d; ++i) ok &= memcmp(&x[i], &xr[i], 4) == 0; /* bit-equal: same ops, same order */
    CHECK(ok, "msgdc path=%s B=%zu grid=%zux%zu d=%zu groups=%zu F=%zu dilations=%zu shift=%zu: differs from the "
              "reference", bk_path_name(path), B, H, W, d, groups, F, n_dil, taps_n);
    blocks[1].dil[0] = W + 1;
    CHECK(bk_msgdc_f32(blocks, NB, x, B, NULL, path) == BK_ERR_ARG, "msgdc: a dilation wider than the grid accepted");
    for (bi = 0; bi < NB; ++bi) {
        for (i = 0; i < 40; ++i) free(vecs[bi][i]);
        for (i = 0; i < 6; ++i) tl_lin_free(&lins[bi][i]);
        for (k = 0; k < n_dil; ++k) free(convf[bi][k]), free((void *)blocks[bi].conv_w[k]);
    }
    free(x), free(xr), free(taps);
}

/* ---- the whole DDIM decode (bk_ddim_decode_f32) against a naive reference of its math (bitkernels.h) ---- */
/* W (n, K) row-major (the torch layout); out[j] = (double) acc[j] + sum_k W[j, k] in[k] in k order */
static void ref_gemv(const float *W, size_t n, size_t ld, size_t k0, const float *in, size_t K, double *acc) {
    size_t j, k;
    for (j = 0; j < n; ++j)
        for (k = 0; k < K; ++k) acc[j] += (double)in[k] * (double)W[j * ld + k0 + k];
}

static void ref_decode(const bk_decoder *dec, const float *w_in, const float *w_h1, const float *w_h2, const float *z,
                       float *x, size_t M, size_t N, size_t S, const float *temb, const float *coef, const float *clip,
                       int path) {
    const size_t d = dec->d, F = dec->n_freqs, P = 6 * (2 * F + 1), T = M * N, hid = dec->hidden;
    const size_t in_dim = P + dec->time_dim + dec->feat + (size_t)dec->pivot_flag;
    float *h = malloc(4 * T * d), *u = malloc(4 * P), *y1 = malloc(4 * hid), *y2 = malloc(4 * hid);
    float *eps = malloc(4 * T * 6);
    double *base = malloc(8 * T * d), *tp = malloc(8 * d), *acc = malloc(8 * (d + hid));
    size_t s, r, j, k, f;
    for (r = 0; r < T; ++r) {
        for (j = 0; j < d; ++j) base[r * d + j] = (double)dec->b_in[j];
        ref_gemv(w_in, d, in_dim, P + dec->time_dim, z + r * dec->feat, dec->feat, base + r * d);
        if (dec->pivot_flag && r % N == 0)
            for (j = 0; j < d; ++j) base[r * d + j] += (double)w_in[j * in_dim + in_dim - 1];
    }
    for (s = 0; s < S; ++s) {
        const float *c = coef + 4 * s;
        for (j = 0; j < d; ++j) tp[j] = 0.0;
        ref_gemv(w_in, d, in_dim, P, temb + s * dec->time_dim, dec->time_dim, tp);
        for (r = 0; r < T; ++r) {
            for (k = 0; k < 6; ++k) {
                for (f = 0; f < F; ++f) {
                    const float e = x[r * 6 + k] * dec->freqs[f];
                    u[k * F + f] = sinf(e), u[6 * F + k * F + f] = cosf(e);
                }
                u[12 * F + k] = x[r * 6 + k];
            }
            for (j = 0; j < d; ++j) acc[j] = base[r * d + j] + tp[j];
            ref_gemv(w_in, d, in_dim, 0, u, P, acc);
            for (j = 0; j < d; ++j) h[r * d + j] = (float)acc[j];
        }
        CHECK(bk_transformer_f32(dec->layers, dec->n_layers, h, M, N, NULL, path) == BK_OK, "reference trunk");
        for (r = 0; r < T; ++r) {
            for (j = 0; j < hid; ++j) acc[j] = (double)dec->b_h1[j];
            ref_gemv(w_h1, hid, d, 0, h + r * d, d, acc);
            for (j = 0; j < hid; ++j) y1[j] = (float)acc[j];
            { /* LayerNorm: moments in double, y = (x * rstd + (-rstd * mean)) * g + b */
                double mean = 0.0, var = 0.0;
                float rstd, sh;
                for (j = 0; j < hid; ++j) mean += y1[j];
                mean /= (double)hid;
                for (j = 0; j < hid; ++j) var += ((double)y1[j] - mean) * ((double)y1[j] - mean);
                rstd = (float)(1.0 / sqrt(var / (double)hid + (double)dec->ln_eps));
                sh = -rstd * (float)mean;
                for (j = 0; j < hid; ++j) {
                    float v = y1[j] * rstd;
                    v = v + sh;
                    v = v * dec->ln_g[j];
                    v = v + dec->ln_b[j];
                    y2[j] = v > 0.0f ? v : 0.0f;
                }
            }
            for (j = 0; j < 6; ++j) acc[j] = (double)dec->b_h2[j];
            ref_gemv(w_h2, 6, hid, 0, y2, hid, acc);
            for (j = 0; j < 6; ++j) eps[r * 6 + j] = (float)acc[j];
        }
        for (j = 0; j < T * 6; ++j) {
            const float o = eps[j]; /* the head's output: the noise, or with predict_x0 the pose */
            const float e = dec->predict_x0 ? (x[j] - c[1] * o) / c[0] : o;
            float x0 = dec->predict_x0 ? o : (x[j] - c[0] * o) / c[1];
            if (clip) x0 = fminf(fmaxf(x0, -clip[j % 6]), clip[j % 6]); /* finite values: the same as the core's */
            x[j] = s + 1 < S ? c[2] * x0 + c[3] * e : x0;
        }
    }
    free(h), free(u), free(y1), free(y2), free(eps), free(base), free(tp), free(acc);
}

static float *transposed(const float *W, size_t n, size_t K) {
    float *t = malloc(4 * n * K);
    size_t j, k;
    for (j = 0; j < n; ++j)
        for (k = 0; k < K; ++k) t[k * n + j] = W[j * K + k];
    return t;
}

static void test_decode(int path) {
    enum { NL = 2 };
    const size_t heads = rnd_in(1, 3), dh = rnd_in(3, 16), d = heads * dh, F = d * rnd_in(1, 2);
    const size_t M = rnd_in(1, 4), N = rnd_in(1, 4), T = M * N, S = rnd_in(1, 4), nf = rnd_in(0, 4);
    const size_t td = rnd_in(0, 9), feat = rnd_in(0, 20), hid = rnd_in(2, 40);
    static int calls = 0;
    const int pivot = (int)(rnd() & 1), predict_x0 = calls++ & 1; /* both outputs on every path */
    const size_t P = 6 * (2 * nf + 1), in_dim = P + td + feat + (size_t)pivot;
    bk_tlayer layers[NL];
    tl_lin lins[NL][6];
    float *vecs[NL][16];
    float *freqs = malloc(4 * (nf + 1)), *w_in = rnd_vec(d * in_dim, -0.3f, 0.3f), *b_in = rnd_vec(d, -0.5f, 0.5f);
    float *w_h1 = rnd_vec(hid * d, -0.2f, 0.2f), *b_h1 = rnd_vec(hid, -0.2f, 0.2f), *g = rnd_vec(hid, 0.5f, 1.5f);
    float *lb = rnd_vec(hid, -0.2f, 0.2f), *w_h2 = rnd_vec(6 * hid, -0.5f, 0.5f), *b_h2 = rnd_vec(6, -0.1f, 0.1f);
    float *z = rnd_vec(T * feat + 1, -2.0f, 2.0f), *temb = rnd_vec(S * td + 1, -1.0f, 1.0f), *coef = malloc(16 * S);
    float *x = rnd_vec(T * 6, -2.0f, 2.0f), *xr = malloc(4 * T * 6), *x1 = malloc(4 * T * 6), *xin = malloc(4 * T * 6);
    float *taps = malloc(4 * S * NL * T * (3 * d + F));
    float clipv[6];
    const float *clip = NULL;
    float *wt_in = transposed(w_in, d, in_dim), *wt_h1 = transposed(w_h1, hid, d), *wt_h2 = transposed(w_h2, 6, hid);
    bk_decoder dec;
    size_t li, i;
    for (i = 0; i < nf; ++i) freqs[i] = (float)(1u << i);
    if (rnd() & 1) { /* bounds that bite: x0 estimates reach several units */
        for (i = 0; i < 6; ++i) clipv[i] = 0.2f + 1.3f * (float)(rnd() % 1000) / 1000.0f;
        clip = clipv;
    }
    for (i = 0; i < S; ++i) { /* sqrt(1 - a), sqrt(a) of a decreasing noise level, then the next step's */
        const float a = 0.2f + 0.7f * (float)i / (float)S, an = 0.2f + 0.7f * (float)(i + 1) / (float)S;
        coef[4 * i] = sqrtf(1.0f - a), coef[4 * i + 1] = sqrtf(a), coef[4 * i + 2] = sqrtf(an);
        coef[4 * i + 3] = sqrtf(1.0f - an);
    }
    for (li = 0; li < NL; ++li) make_layer(&layers[li], lins[li], vecs[li], d, heads, F, (int)(rnd() & 1), 0);
    memset(&dec, 0, sizeof(dec));
    dec.layers = layers, dec.n_layers = NL, dec.d = d, dec.feat = feat, dec.n_freqs = nf, dec.time_dim = td;
    dec.hidden = hid, dec.pivot_flag = pivot, dec.predict_x0 = predict_x0, dec.freqs = freqs, dec.w_in_t = wt_in;
    dec.b_in = b_in, dec.w_h1_t = wt_h1, dec.b_h1 = b_h1, dec.ln_g = g, dec.ln_b = lb, dec.ln_eps = 1e-5f;
    dec.w_h2_t = wt_h2, dec.b_h2 = b_h2;
    memcpy(xr, x, 4 * T * 6), memcpy(x1, x, 4 * T * 6), memcpy(xin, x, 4 * T * 6);
    CHECK(bk_ddim_decode_f32(&dec, z, x, M, N, S, temb, coef, clip, taps, path) == BK_OK, "decode run");
    ref_decode(&dec, w_in, w_h1, w_h2, z, xr, M, N, S, temb, coef, clip, path);
    CHECK(memcmp(x, xr, 4 * T * 6) == 0, "decode path=%s M=%zu N=%zu S=%zu d=%zu F=%zu feat=%zu time=%zu hid=%zu "
          "pivot=%d x0=%d: not bit-equal to the reference", bk_path_name(path), M, N, S, d, nf, feat, td, hid, pivot,
          predict_x0);
    if (clip) {
        int inside = 1;
        for (i = 0; i < T * 6; ++i) inside &= fabsf(x[i]) <= clip[i % 6];
        CHECK(inside, "decode path=%s: a final x0 outside its clip bounds", bk_path_name(path));
    }
    /* the taps: the trunk's inputs, step after step; without taps the same result */
    CHECK(bk_ddim_decode_f32(&dec, z, x1, M, N, S, temb, coef, clip, NULL, path) == BK_OK &&
              memcmp(x, x1, 4 * T * 6) == 0, "decode without taps differs");
    {
        int finite = 1;
        for (i = 0; i < S * bk_tlayer_tap_floats(layers, NL, T); ++i) finite &= isfinite(taps[i]) != 0;
        CHECK(finite, "decode taps not all written");
    }
    /* the flat description of the real parts */
    {
        int64_t table[1 + BK_DEC_FIELDS];
        float *fb = malloc(4 * (nf + 2 * d * in_dim + d + hid * d + 4 * hid + 6 * hid + 8));
        size_t at = 0;
        bk_decoder parsed;
#define PUTF(ptr, len) (memcpy(fb + at, (ptr), 4 * (len)), at += (len), (int64_t)(at - (len)))
        table[0] = BK_DEC_FIELDS;
        table[1 + BK_DEC_D] = (int64_t)d, table[1 + BK_DEC_FEAT] = (int64_t)feat, table[1 + BK_DEC_NFREQ] = (int64_t)nf;
        table[1 + BK_DEC_TDIM] = (int64_t)td, table[1 + BK_DEC_HID] = (int64_t)hid, table[1 + BK_DEC_PIVOT] = pivot;
        table[1 + BK_DEC_PRED] = predict_x0;
        table[1 + BK_DEC_FREQS] = PUTF(freqs, nf), table[1 + BK_DEC_WIN] = PUTF(wt_in, d * in_dim);
        table[1 + BK_DEC_BIN] = PUTF(b_in, d), table[1 + BK_DEC_WH1] = PUTF(wt_h1, hid * d);
        table[1 + BK_DEC_BH1] = PUTF(b_h1, hid), table[1 + BK_DEC_LNG] = PUTF(g, hid);
        table[1 + BK_DEC_LNB] = PUTF(lb, hid), table[1 + BK_DEC_LNEPS] = PUTF(&dec.ln_eps, 1);
        table[1 + BK_DEC_WH2] = PUTF(wt_h2, 6 * hid), table[1 + BK_DEC_BH2] = PUTF(b_h2, 6);
#undef PUTF
        CHECK(bk_decoder_from_table(table, 1 + BK_DEC_FIELDS, fb, at, layers, NL, &parsed) == BK_OK, "decoder table");
        memcpy(x1, xin, 4 * T * 6);
        CHECK(bk_ddim_decode_f32(&parsed, z, x1, M, N, S, temb, coef, clip, NULL, path) == BK_OK &&
                  memcmp(x, x1, 4 * T * 6) == 0, "table decoder differs from the direct one");
        CHECK(bk_decoder_from_table(table, 1 + BK_DEC_FIELDS, fb, at - 1, layers, NL, &parsed) == BK_ERR_ARG,
              "a short float blob accepted");
        table[1 + BK_DEC_PIVOT] = 2;
        CHECK(bk_decoder_from_table(table, 1 + BK_DEC_FIELDS, fb, at, layers, NL, &parsed) == BK_ERR_ARG,
              "a bad pivot flag accepted");
        table[1 + BK_DEC_PIVOT] = pivot, table[1 + BK_DEC_PRED] = 2;
        CHECK(bk_decoder_from_table(table, 1 + BK_DEC_FIELDS, fb, at, layers, NL, &parsed) == BK_ERR_ARG,
              "a bad prediction flag accepted");
        free(fb);
    }
    { /* a negative or NaN bound is refused */
        float bad[6] = {1, 1, 1, 1, 1, -1};
        CHECK(bk_ddim_decode_f32(&dec, z, x1, M, N, S, temb, coef, bad, NULL, path) == BK_ERR_ARG,
              "a negative clip bound accepted");
        bad[5] = NAN;
        CHECK(bk_ddim_decode_f32(&dec, z, x1, M, N, S, temb, coef, bad, NULL, path) == BK_ERR_ARG,
              "a NaN clip bound accepted");
    }
    dec.n_layers = 0;
    CHECK(bk_ddim_decode_f32(&dec, z, x, M, N, S, temb, coef, NULL, NULL, path) == BK_ERR_ARG, "no trunk accepted");
    for (li = 0; li < NL; ++li) {
        for (i = 0; i < 16; ++i) free(vecs[li][i]);
        for (i = 0; i < 6; ++i) tl_lin_free(&lins[li][i]);
    }
    free(freqs), free(w_in), free(b_in), free(w_h1), free(b_h1), free(g), free(lb), free(w_h2), free(b_h2);
    free(z), free(temb), free(coef), free(x), free(xr), free(x1), free(xin), free(taps);
    free(wt_in), free(wt_h1), free(wt_h2);
}

int main(void) {
    int path, tested = 0, trial;
    printf("compiled paths:");
    for (path = BK_PATH_SCALAR; path <= BK_PATH_NEON; ++path)
        if (bk_path_compiled(path)) printf(" %s%s", bk_path_name(path), bk_path_supported(path) ? "" : "(no CPU support)");
    printf("\nbest path: %s\n", bk_path_name(bk_best_path()));
    for (path = BK_PATH_SCALAR; path <= BK_PATH_NEON; ++path) {
        if (!bk_path_supported(path)) {
            /* a path the CPU lacks must be refused, never executed */
            CHECK(bk_resolve_path(path) == BK_ERR_UNSUPPORTED, "unsupported %s not refused", bk_path_name(path));
            continue;
        }
        ++tested;
        for (trial = 0; trial < 40; ++trial) {
            test_gemm(path, trial % 4 == 3 ? 3 : 1, 0, 1);
            test_gemm(path, trial % 4 == 1 ? 2 : 1, 1, 1 + trial % 3);
        }
        for (trial = 0; trial < 25; ++trial) test_conv(path, trial % 5 == 4 ? 2 : 1);
        test_stream(path);
        for (trial = 0; trial < 12; ++trial) test_transformer(path), test_msmha(path), test_msgdc(path);
        for (trial = 0; trial < 24; ++trial) test_decode(path);
        printf("path %-6s checked\n", bk_path_name(path));
    }
    CHECK(bk_resolve_path(99) == BK_ERR_ARG, "bad path id accepted");
    CHECK(bk_path_from_name("avx3") == BK_ERR_ARG, "bad path name accepted");
    test_thresholds();
    printf("%d checks, %d failures, %d paths executed\n", checks, failures, tested);
    return failures == 0 && tested >= 1 ? 0 : 1;
}
