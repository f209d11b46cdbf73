/* test_kernels.c - checks every dispatch path this CPU supports against naive integer references.
 * Exit status 0 when every check passes; prints one line per failed check and a summary. */
#include "bitkernels.h"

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
    const size_t M = rnd_in(1, 23), N = rnd_in(1, 45), K = rnd_in(1, 300);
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
        printf("path %-6s checked\n", bk_path_name(path));
    }
    CHECK(bk_resolve_path(99) == BK_ERR_ARG, "bad path id accepted");
    CHECK(bk_path_from_name("avx3") == BK_ERR_ARG, "bad path name accepted");
    test_thresholds();
    printf("%d checks, %d failures, %d paths executed\n", checks, failures, tested);
    return failures == 0 && tested >= 1 ? 0 : 1;
}
