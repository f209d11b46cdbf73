/* bk_core.c - dispatch, packing, the tiled GEMM driver with its thread split, exact thresholds and the binary
 * grouped / dilated conv2d (im2col of packed bits). Plain C99 + POSIX threads. */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 200809L /* pthreads under -std=c99 */
#endif
#include "bk_internal.h"

#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

size_t bk_words(size_t nbits) { return (nbits + 63) / 64; }
size_t bk_panel_words(size_t n, size_t kw) { return (n + BK_NR - 1) / BK_NR * kw * BK_NR; }

/* ------------------------------------------------------------------ dispatch */
static const char *const bk_names[] = {"auto", "scalar", "avx2", "avx512", "neon"};

const char *bk_path_name(int path) { return (path >= 0 && path <= BK_PATH_NEON) ? bk_names[path] : "?"; }

int bk_path_from_name(const char *name) {
    int p;
    if (!name) return BK_ERR_ARG;
    for (p = 0; p <= BK_PATH_NEON; ++p)
        if (strcmp(name, bk_names[p]) == 0) return p;
    return BK_ERR_ARG;
}

int bk_path_compiled(int path) {
    switch (path) {
    case BK_PATH_SCALAR: return 1;
#ifdef BK_X86
    case BK_PATH_AVX2:
    case BK_PATH_AVX512: return 1;
#endif
#ifdef BK_ARM64
    case BK_PATH_NEON: return 1;
#endif
    default: return 0;
    }
}

int bk_path_supported(int path) {
    if (!bk_path_compiled(path)) return 0;
    switch (path) {
    case BK_PATH_SCALAR: return 1;
#ifdef BK_X86
    case BK_PATH_AVX2: return bk_cpu_has_avx2();
    case BK_PATH_AVX512: return bk_cpu_has_avx512();
#endif
#ifdef BK_ARM64
    case BK_PATH_NEON: return 1;
#endif
    default: return 0;
    }
}

int bk_best_path(void) {
    if (bk_path_supported(BK_PATH_AVX512)) return BK_PATH_AVX512;
    if (bk_path_supported(BK_PATH_AVX2)) return BK_PATH_AVX2;
    if (bk_path_supported(BK_PATH_NEON)) return BK_PATH_NEON;
    return BK_PATH_SCALAR;
}

int bk_resolve_path(int requested) {
    if (requested == BK_PATH_AUTO) {
        const char *env = getenv("BILOC_KERNEL_PATH");
        if (env && *env) {
            requested = bk_path_from_name(env);
            if (requested < 0) return BK_ERR_ARG;
        }
        if (requested == BK_PATH_AUTO) return bk_best_path();
    }
    if (requested < BK_PATH_SCALAR || requested > BK_PATH_NEON) return BK_ERR_ARG;
    return bk_path_supported(requested) ? requested : BK_ERR_UNSUPPORTED;
}

const char *bk_error_string(int code) {
    switch (code) {
    case BK_OK: return "ok";
    case BK_ERR_ARG: return "invalid argument (sizes, strides, kinds or path name)";
    case BK_ERR_UNSUPPORTED: return "dispatch path not supported by this CPU or build";
    case BK_ERR_NOMEM: return "out of memory";
    case BK_ERR_THREAD: return "thread creation failed";
    default: return "unknown error";
    }
}

static int bk_ops_for(int path, bk_ops *ops) {
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    ops->micro = bk_micro_scalar;
    ops->epi = bk_epi_scalar;
    ops->tiles = NULL;
    ops->pack = bk_pack_scalar;
    ops->stream = bk_stream_scalar;
#ifdef BK_X86
    if (p == BK_PATH_AVX2 || p == BK_PATH_AVX512) {
        ops->micro = bk_micro_avx2;
        ops->epi = bk_epi_avx2;
        ops->tiles = bk_tiles_avx2;
        ops->pack = bk_pack_avx2;
        ops->stream = bk_stream_avx2;
    }
    if (p == BK_PATH_AVX512) {
        ops->micro = bk_micro_avx512;
        ops->tiles = bk_tiles_avx512;
        ops->stream = bk_stream_avx512;
    }
#endif
#ifdef BK_ARM64
    if (p == BK_PATH_NEON) {
        ops->micro = bk_micro_neon;
        ops->stream = bk_stream_neon;
    }
#endif
    return p;
}

/* ------------------------------------------------------------------ profile */
#if defined(__GNUC__) || defined(__clang__)
#define BK_TLS __thread /* per thread: a benchmark's profile does not see other threads' calls */
#else
#define BK_TLS
#endif
static BK_TLS int bk_prof_on;
static BK_TLS double bk_prof_acc[BK_PROF_SLOTS];

void bk_profile_enable(int on) {
    int i;
    if (on)
        for (i = 0; i < BK_PROF_SLOTS; ++i) bk_prof_acc[i] = 0.0;
    bk_prof_on = on != 0;
}

void bk_profile_read(double *out) {
    int i;
    for (i = 0; i < BK_PROF_SLOTS; ++i) out[i] = bk_prof_acc[i];
}

double bk_prof_start(void) {
    struct timespec ts;
    if (!bk_prof_on || clock_gettime(CLOCK_MONOTONIC, &ts) != 0) return 0.0;
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

void bk_prof_stop(int slot, double t0) {
    const double t1 = t0 > 0.0 ? bk_prof_start() : 0.0;
    if (t1 > 0.0 && slot >= 0 && slot < BK_PROF_SLOTS) bk_prof_acc[slot] += t1 - t0;
}

/* ------------------------------------------------------------------ packing */
int bk_pack_rows_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, ptrdiff_t sk, const float *offset,
                     uint64_t *out, size_t ldo, int path) {
    bk_ops ops;
    size_t i, k, wd;
    const size_t kw = bk_words(K);
    const int p = bk_ops_for(path, &ops);
    if (p < 0) return p;
    if (ldo < kw || (M > 0 && (!x || !out))) return BK_ERR_ARG;
    if (sk == 1) {
        ops.pack(x, M, K, sm, offset, out, ldo);
        return BK_OK;
    }
    for (i = 0; i < M; ++i) {
        uint64_t *o = out + i * ldo;
        for (wd = 0; wd < ldo; ++wd) o[wd] = 0;
        for (k = 0; k < K; ++k) {
            const float raw = x[(ptrdiff_t)i * sm + (ptrdiff_t)k * sk];
            const float v = offset ? raw - offset[k] : raw;
            o[k >> 6] |= (uint64_t)(v < 0.0f) << (k & 63);
        }
    }
    return BK_OK;
}

int bk_pack_levels_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, ptrdiff_t sk, int planes, uint64_t *out,
                       size_t ldo, size_t plane_stride) {
    size_t i, k, wd;
    int p;
    if (planes < 1 || ldo < bk_words(K) || (planes > 1 && plane_stride < M * ldo)) return BK_ERR_ARG;
    for (p = 0; p < planes; ++p)
        for (i = 0; i < M; ++i)
            for (wd = 0; wd < ldo; ++wd) out[(size_t)p * plane_stride + i * ldo + wd] = 0;
    if (planes <= 8) { /* the words of every plane in registers */
        for (i = 0; i < M; ++i)
            for (wd = 0; wd < bk_words(K); ++wd) {
                uint64_t acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
                const size_t k1 = (wd + 1) * 64 < K ? (wd + 1) * 64 : K;
                for (k = wd * 64; k < k1; ++k) {
                    const float q = x[(ptrdiff_t)i * sm + (ptrdiff_t)k * sk];
                    for (p = 0; p < planes; ++p) acc[p] |= (uint64_t)(q >= (float)(p + 1)) << (k & 63);
                }
                for (p = 0; p < planes; ++p) out[(size_t)p * plane_stride + i * ldo + wd] = acc[p];
            }
        return BK_OK;
    }
    for (i = 0; i < M; ++i)
        for (k = 0; k < K; ++k) {
            const float q = x[(ptrdiff_t)i * sm + (ptrdiff_t)k * sk];
            for (p = 0; p < planes; ++p) /* branch-free */
                out[(size_t)p * plane_stride + i * ldo + (k >> 6)] |= (uint64_t)(q >= (float)(p + 1)) << (k & 63);
        }
    return BK_OK;
}

void bk_pack_panels(const uint64_t *rows, size_t N, size_t kw, size_t ldr, uint64_t *panels) {
    const size_t np = (N + BK_NR - 1) / BK_NR;
    size_t p, k, r;
    for (p = 0; p < np; ++p)
        for (k = 0; k < kw; ++k)
            for (r = 0; r < BK_NR; ++r) {
                const size_t n = p * BK_NR + r;
                panels[(p * kw + k) * BK_NR + r] = n < N ? rows[n * ldr + k] : 0;
            }
}

int bk_pack_panels_f32(const float *x, size_t N, size_t K, ptrdiff_t sn, ptrdiff_t sk, uint64_t *panels) {
    const size_t kw = bk_words(K), np = (N + BK_NR - 1) / BK_NR;
    size_t n, k;
    if (N > 0 && (!x || !panels)) return BK_ERR_ARG;
    memset(panels, 0, np * kw * BK_NR * sizeof(uint64_t));
    if (sn == 1 && sk != 1) { /* columns contiguous (e.g. V read as V^T): 8 columns of one word in registers */
        size_t p, wd;
        for (p = 0; p < np; ++p) {
            const size_t n0 = p * BK_NR, nn = N - n0 < BK_NR ? N - n0 : BK_NR;
            for (wd = 0; wd < kw; ++wd) {
                uint64_t acc[BK_NR] = {0, 0, 0, 0, 0, 0, 0, 0};
                const size_t k1 = (wd + 1) * 64 < K ? (wd + 1) * 64 : K;
                size_t r;
                for (k = wd * 64; k < k1; ++k) {
                    const float *xr = x + (ptrdiff_t)k * sk + (ptrdiff_t)n0;
                    const unsigned sh = (unsigned)(k & 63);
                    if (nn == BK_NR) {
                        for (r = 0; r < BK_NR; ++r) acc[r] |= (uint64_t)(xr[r] < 0.0f) << sh;
                    } else {
                        for (r = 0; r < nn; ++r) acc[r] |= (uint64_t)(xr[r] < 0.0f) << sh;
                    }
                }
                for (r = 0; r < BK_NR; ++r) panels[(p * kw + wd) * BK_NR + r] = acc[r];
            }
        }
        return BK_OK;
    }
    for (n = 0; n < N; ++n) {
        uint64_t *col = panels + (n / BK_NR) * kw * BK_NR + (n % BK_NR);
        const float *xn = x + (ptrdiff_t)n * sn;
        size_t wd;
        for (wd = 0; wd < kw; ++wd) { /* one word in a register, branch-free: signs are random */
            const size_t k1 = (wd + 1) * 64 < K ? (wd + 1) * 64 : K;
            uint64_t word = 0;
            for (k = wd * 64; k < k1; ++k) word |= (uint64_t)(xn[(ptrdiff_t)k * sk] < 0.0f) << (k & 63);
            col[wd * BK_NR] = word;
        }
    }
    return BK_OK;
}

size_t bk_conv_weight_words(size_t Cout, size_t Cin_g, size_t kh, size_t kw, size_t groups) {
    if (groups == 0 || Cout % groups) return 0;
    return groups * bk_panel_words(Cout / groups, bk_words(kh * kw * Cin_g));
}

int bk_pack_conv_weights_f32(const float *w, size_t Cout, size_t Cin_g, size_t kh, size_t kw, size_t groups,
                             uint64_t *out, size_t *n_words) {
    const size_t taps = kh * kw, kwg = bk_words(taps * Cin_g);
    size_t g, oc, c, t, total;
    if (groups == 0 || Cout % groups || Cin_g == 0 || taps == 0) return BK_ERR_ARG;
    total = bk_conv_weight_words(Cout, Cin_g, kh, kw, groups);
    memset(out, 0, total * sizeof(uint64_t));
    for (g = 0; g < groups; ++g) {
        const size_t cout_g = Cout / groups;
        uint64_t *blk = out + g * bk_panel_words(cout_g, kwg);
        for (oc = 0; oc < cout_g; ++oc) {
            uint64_t *col = blk + (oc / BK_NR) * kwg * BK_NR + (oc % BK_NR);
            const float *wo = w + (g * cout_g + oc) * Cin_g * taps;
            for (c = 0; c < Cin_g; ++c)
                for (t = 0; t < taps; ++t)
                    if (wo[c * taps + t] < 0.0f) {
                        const size_t bit = t * Cin_g + c;
                        col[(bit >> 6) * BK_NR] |= 1ULL << (bit & 63);
                    }
        }
    }
    if (n_words) *n_words = total;
    return BK_OK;
}

/* ------------------------------------------------------------------ GEMM driver */
typedef struct {
    const bk_gemm_desc *d;
    const bk_ops *ops;
    const int32_t *rowbase; /* AND: popcount of each row over planes; NULL for XOR */
    size_t t0, t1, m_tiles;
} bk_job;

static void bk_tiles_generic(const bk_gemm_desc *d, const bk_ops *ops, size_t panel, size_t mt0, size_t mt1,
                             const int32_t *rowbase) {
    int32_t P[BK_MR * BK_NR];
    int32_t kbase[BK_MR];
    const uint64_t *arows[BK_MR];
    const size_t j0 = panel * BK_NR;
    const int nr = (int)(d->N - j0 < BK_NR ? d->N - j0 : BK_NR);
    size_t mt;
    int r;
    for (r = 0; r < BK_MR; ++r) kbase[r] = (int32_t)d->K;
    for (mt = mt0; mt < mt1; ++mt) {
        const size_t i0 = mt * BK_MR;
        const int mr = (int)(d->M - i0 < BK_MR ? d->M - i0 : BK_MR);
        for (r = 0; r < BK_MR; ++r) arows[r] = d->a + (i0 + (size_t)(r < mr ? r : mr - 1)) * d->lda;
        ops->micro(d->op, arows, d->planes, d->plane_stride, d->w + panel * d->kw * BK_NR, d->kw, P);
        ops->epi(d, P, i0, mr, j0, nr, rowbase ? rowbase + i0 : kbase);
    }
}

/* Tiles t0 .. t1 - 1 in panel-major order (t = panel * m_tiles + row tile). */
static void bk_run_tiles(const bk_job *job) {
    size_t t = job->t0;
    while (t < job->t1) {
        const size_t panel = t / job->m_tiles, mt0 = t % job->m_tiles;
        const size_t mt1 = job->t1 - t < job->m_tiles - mt0 ? mt0 + (job->t1 - t) : job->m_tiles;
        if (job->ops->tiles)
            job->ops->tiles(job->d, panel, mt0, mt1, job->rowbase);
        else
            bk_tiles_generic(job->d, job->ops, panel, mt0, mt1, job->rowbase);
        t += mt1 - mt0;
    }
}

static void *bk_thread_main(void *arg) {
    bk_run_tiles((const bk_job *)arg);
    return NULL;
}

#define BK_MAX_THREADS 256

int bk_gemm(const bk_gemm_desc *d, int path, int threads) {
    bk_ops ops;
    int32_t *rowbase = NULL;
    size_t m_tiles, n_panels, total, nthr, i;
    int rc = BK_OK;
    const int p = bk_ops_for(path, &ops);
    if (p < 0) return p;
    if (!d || (d->op != BK_OP_XOR && d->op != BK_OP_AND) || d->planes < 1 || (d->op == BK_OP_XOR && d->planes != 1))
        return BK_ERR_ARG;
    if (d->kw < bk_words(d->K) || d->lda < d->kw || d->K > 0x3fffffff) return BK_ERR_ARG;
    if (d->out_kind != BK_OUT_INT32 && d->out_kind != BK_OUT_F32 && d->out_kind != BK_OUT_BITS) return BK_ERR_ARG;
    if (d->out_kind == BK_OUT_BITS && (!d->thr || d->ldo * 8 < d->N)) return BK_ERR_ARG;
    if (d->out_kind != BK_OUT_BITS && d->ldo < d->N) return BK_ERR_ARG;
    if (d->corr && d->ldcorr < d->N) return BK_ERR_ARG;
    if (d->M == 0 || d->N == 0) return BK_OK;
    if (!d->a || !d->w || !d->out) return BK_ERR_ARG;
    if (threads < 1) threads = 1;
    if (threads > BK_MAX_THREADS) threads = BK_MAX_THREADS;
    if (d->op == BK_OP_AND) {
        int pl;
        rowbase = (int32_t *)malloc((d->M + BK_MR) * sizeof(int32_t));
        if (!rowbase) return BK_ERR_NOMEM;
        for (i = 0; i < d->M; ++i) {
            uint32_t s = 0;
            size_t k;
            for (pl = 0; pl < d->planes; ++pl) {
                const uint64_t *row = d->a + (size_t)pl * d->plane_stride + i * d->lda;
                for (k = 0; k < d->kw; ++k) s += BK_POP64(row[k]);
            }
            rowbase[i] = (int32_t)s;
        }
    }
    m_tiles = (d->M + BK_MR - 1) / BK_MR;
    n_panels = (d->N + BK_NR - 1) / BK_NR;
    total = m_tiles * n_panels;
    nthr = (size_t)threads < total ? (size_t)threads : total;
    if (nthr <= 1) {
        bk_job job;
        job.d = d;
        job.ops = &ops;
        job.rowbase = rowbase;
        job.t0 = 0;
        job.t1 = total;
        job.m_tiles = m_tiles;
        bk_run_tiles(&job);
    } else {
        bk_job jobs[BK_MAX_THREADS];
        pthread_t tid[BK_MAX_THREADS];
        int started[BK_MAX_THREADS];
        for (i = 0; i < nthr; ++i) {
            jobs[i].d = d;
            jobs[i].ops = &ops;
            jobs[i].rowbase = rowbase;
            jobs[i].t0 = total * i / nthr;
            jobs[i].t1 = total * (i + 1) / nthr;
            jobs[i].m_tiles = m_tiles;
        }
        for (i = 1; i < nthr; ++i) started[i] = pthread_create(&tid[i], NULL, bk_thread_main, &jobs[i]) == 0;
        bk_run_tiles(&jobs[0]);
        for (i = 1; i < nthr; ++i) {
            if (started[i])
                pthread_join(tid[i], NULL);
            else
                bk_run_tiles(&jobs[i]); /* could not start a thread: do its share here */
        }
    }
    free(rowbase);
    return rc;
}

/* ------------------------------------------------------------------ fused entry points */
int bk_linear_f32(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, const uint64_t *w, size_t N,
                  int out_kind, const float *scale, const float *bias, const int32_t *thr, const uint8_t *flip,
                  void *out, size_t ldo, int path, int threads) {
    const size_t kw = bk_words(K);
    uint64_t stackbuf[1024];
    uint64_t *a;
    bk_gemm_desc d;
    int rc;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    a = M * kw <= 1024 ? stackbuf : (uint64_t *)malloc(M * kw * sizeof(uint64_t));
    if (!a) return BK_ERR_NOMEM;
    rc = bk_pack_rows_f32(x, M, K, sm, 1, offset, a, kw, p);
    if (rc == BK_OK) {
        memset(&d, 0, sizeof(d));
        d.op = BK_OP_XOR;
        d.a = a;
        d.M = M;
        d.lda = kw;
        d.planes = 1;
        d.w = w;
        d.N = N;
        d.K = K;
        d.kw = kw;
        d.out_kind = out_kind;
        d.scale = scale;
        d.bias = bias;
        d.thr = thr;
        d.flip = flip;
        d.out = out;
        d.ldo = ldo;
        rc = bk_gemm(&d, p, threads);
    }
    if (a != stackbuf) free(a);
    return rc;
}

int bk_qk_f32(const float *q, const float *k, size_t B, size_t M, size_t N, size_t d, int32_t *out, int path,
              int threads) {
    const size_t kw = bk_words(d);
    uint64_t *a, *wp;
    size_t b;
    int rc = BK_OK;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    a = (uint64_t *)malloc((M * kw + bk_panel_words(N, kw) + 1) * sizeof(uint64_t));
    if (!a) return BK_ERR_NOMEM;
    wp = a + M * kw;
    for (b = 0; b < B && rc == BK_OK; ++b) {
        bk_gemm_desc g;
        rc = bk_pack_rows_f32(q + b * M * d, M, d, (ptrdiff_t)d, 1, NULL, a, kw, p);
        if (rc) break;
        bk_pack_panels_f32(k + b * N * d, N, d, (ptrdiff_t)d, 1, wp);
        memset(&g, 0, sizeof(g));
        g.op = BK_OP_XOR;
        g.a = a;
        g.M = M;
        g.lda = kw;
        g.planes = 1;
        g.w = wp;
        g.N = N;
        g.K = d;
        g.kw = kw;
        g.out_kind = BK_OUT_INT32;
        g.out = out + b * M * N;
        g.ldo = N;
        rc = bk_gemm(&g, p, threads);
    }
    free(a);
    return rc;
}

int bk_attn_v_f32(const float *levels, const float *v, size_t B, size_t M, size_t N, size_t d, int planes,
                  int32_t *out, int path, int threads) {
    const size_t kw = bk_words(N);
    uint64_t *a, *wp;
    size_t b;
    int rc = BK_OK;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    if (planes < 1) return BK_ERR_ARG;
    a = (uint64_t *)malloc(((size_t)planes * M * kw + bk_panel_words(d, kw) + 1) * sizeof(uint64_t));
    if (!a) return BK_ERR_NOMEM;
    wp = a + (size_t)planes * M * kw;
    for (b = 0; b < B && rc == BK_OK; ++b) {
        bk_gemm_desc g;
        rc = bk_pack_levels_f32(levels + b * M * N, M, N, (ptrdiff_t)N, 1, planes, a, kw, M * kw);
        if (rc) break;
        bk_pack_panels_f32(v + b * N * d, d, N, 1, (ptrdiff_t)d, wp); /* column j of the GEMM = channel j of v */
        memset(&g, 0, sizeof(g));
        g.op = BK_OP_AND;
        g.a = a;
        g.M = M;
        g.lda = kw;
        g.planes = planes;
        g.plane_stride = M * kw;
        g.w = wp;
        g.N = d;
        g.K = N;
        g.kw = kw;
        g.out_kind = BK_OUT_INT32;
        g.out = out + b * M * d;
        g.ldo = d;
        rc = bk_gemm(&g, p, threads);
    }
    free(a);
    return rc;
}

/* ------------------------------------------------------------------ thresholds */
static float bk_affine(int32_t acc, float s, float b) {
    float v = (float)acc * s; /* two roundings, like torch's acc * s + b (built with -ffp-contract=off) */
    v = v + b;
    return v;
}

int bk_thresholds_from_affine(const float *scale, const float *bias, size_t N, size_t K, int32_t *thr,
                              uint8_t *flip) {
    size_t j;
    if (K > 0x3fffffff || !thr || !flip) return BK_ERR_ARG;
    for (j = 0; j < N; ++j) {
        const float s = scale ? scale[j] : 1.0f, b = bias ? bias[j] : 0.0f;
        const int falling = s < 0.0f; /* f(acc) non-increasing in acc: {f < 0} is a suffix */
        int64_t lo = -(int64_t)K, hi = (int64_t)K + 1;
        while (lo < hi) {
            const int64_t mid = lo + (hi - lo) / 2;
            const int neg = bk_affine((int32_t)mid, s, b) < 0.0f;
            /* rising: first acc with f >= 0; falling: first acc with f < 0 */
            if (falling ? neg : !neg)
                hi = mid;
            else
                lo = mid + 1;
        }
        thr[j] = (int32_t)lo;
        flip[j] = (uint8_t)falling;
    }
    return BK_OK;
}

/* ------------------------------------------------------------------ conv2d */
size_t bk_conv_out_dim(size_t in, size_t k, size_t stride, size_t pad, size_t dil) {
    const size_t span = dil * (k - 1) + 1;
    if (k == 0 || stride == 0 || dil == 0 || in + 2 * pad < span) return 0;
    return (in + 2 * pad - span) / stride + 1;
}

/* ORs nbits bits of src starting at bit soff into dst starting at bit doff (dst bits there must be 0). */
static void bk_copy_bits(uint64_t *dst, size_t doff, const uint64_t *src, size_t soff, size_t nbits) {
    while (nbits > 0) {
        const size_t n = nbits < 64 ? nbits : 64;
        const size_t sw = soff >> 6, sb = soff & 63, dw = doff >> 6, db = doff & 63;
        uint64_t v = src[sw] >> sb;
        if (sb && sb + n > 64) v |= src[sw + 1] << (64 - sb);
        if (n < 64) v &= (1ULL << n) - 1;
        dst[dw] |= v << db;
        if (db && db + n > 64) dst[dw + 1] |= v >> (64 - db);
        soff += n;
        doff += n;
        nbits -= n;
    }
}

static uint32_t bk_pop_range(const uint64_t *words, size_t off, size_t nbits) {
    uint32_t s = 0;
    while (nbits > 0) {
        const size_t n = nbits < 64 ? nbits : 64;
        const size_t w = off >> 6, b = off & 63;
        uint64_t v = words[w] >> b;
        if (b && b + n > 64) v |= words[w + 1] << (64 - b);
        if (n < 64) v &= (1ULL << n) - 1;
        s += BK_POP64(v);
        off += n;
        nbits -= n;
    }
    return s;
}

int bk_conv2d(const bk_conv_desc *d, int path, int threads) {
    bk_ops ops;
    size_t OH, OW, cin_g, cout_g, taps, kg, kwg, lda, cw, mrows, opix, n, h, oh, ow, g, t;
    uint64_t *pix = NULL, *cols = NULL, *colw = NULL;
    uint8_t *valid = NULL;
    int32_t *corr = NULL, *tapsum = NULL;
    int any_pad = 0, rc = BK_OK;
    const int p = bk_ops_for(path, &ops);
    if (p < 0) return p;
    if (!d || !d->x || !d->w || !d->out || d->groups == 0 || d->C % d->groups || d->Cout % d->groups) return BK_ERR_ARG;
    if (d->out_kind != BK_OUT_INT32 && d->out_kind != BK_OUT_F32 && d->out_kind != BK_OUT_BITS) return BK_ERR_ARG;
    cin_g = d->C / d->groups;
    cout_g = d->Cout / d->groups;
    if (d->out_kind == BK_OUT_BITS && (!d->thr || (d->groups > 1 && cout_g % 8))) return BK_ERR_ARG;
    OH = bk_conv_out_dim(d->H, d->kh, d->stride_h, d->pad_h, d->dil_h);
    OW = bk_conv_out_dim(d->W, d->kw, d->stride_w, d->pad_w, d->dil_w);
    if (OH == 0 || OW == 0 || d->N == 0) return BK_ERR_ARG;
    taps = d->kh * d->kw;
    kg = taps * cin_g;
    kwg = bk_words(kg);
    lda = d->groups * kwg;
    cw = bk_words(d->C);
    opix = OH * OW;
    mrows = d->N * opix;

    pix = (uint64_t *)calloc(d->N * d->H * d->W * cw, sizeof(uint64_t));
    cols = (uint64_t *)calloc(mrows * lda, sizeof(uint64_t));
    valid = (uint8_t *)malloc(opix * taps);
    if (!pix || !cols || !valid) {
        rc = BK_ERR_NOMEM;
        goto done;
    }
    /* 1. every input pixel's channels -> bits (bit = (x - offset_c) < 0) */
    for (n = 0; n < d->N; ++n)
        for (h = 0; h < d->H; ++h) {
            const float *xr = d->x + (ptrdiff_t)n * d->sn + (ptrdiff_t)h * d->sh;
            rc = bk_pack_rows_f32(xr, d->W, d->C, d->sw, d->sc, d->offset, pix + (n * d->H + h) * d->W * cw, cw, p);
            if (rc) goto done;
        }
    /* 2. which taps of each output pixel fall inside the image (zero padding elsewhere) */
    for (oh = 0; oh < OH; ++oh)
        for (ow = 0; ow < OW; ++ow) {
            size_t i, j;
            for (i = 0, t = 0; i < d->kh; ++i)
                for (j = 0; j < d->kw; ++j, ++t) {
                    const ptrdiff_t ih = (ptrdiff_t)(oh * d->stride_h + i * d->dil_h) - (ptrdiff_t)d->pad_h;
                    const ptrdiff_t iw = (ptrdiff_t)(ow * d->stride_w + j * d->dil_w) - (ptrdiff_t)d->pad_w;
                    const int ok = ih >= 0 && iw >= 0 && ih < (ptrdiff_t)d->H && iw < (ptrdiff_t)d->W;
                    valid[(oh * OW + ow) * taps + t] = (uint8_t)ok;
                    any_pad |= !ok;
                }
        }
    /* 3. im2col of packed bits, tap-major within each group; padded taps stay 0 (+1) and are corrected below */
    {
        const size_t G = d->groups, KH = d->kh, KW = d->kw, H = d->H, W = d->W;
        const uint64_t low = cin_g < 64 ? (1ULL << cin_g) - 1 : ~0ULL;
        ptrdiff_t *tap_off = (ptrdiff_t *)malloc(taps * sizeof(ptrdiff_t)); /* pixel offset of each tap */
        int fast = cin_g <= 64;
        size_t i, j;
        if (!tap_off) {
            rc = BK_ERR_NOMEM;
            goto done;
        }
        for (i = 0, t = 0; i < KH; ++i)
            for (j = 0; j < KW; ++j, ++t) {
                tap_off[t] = ((ptrdiff_t)(i * d->dil_h) - (ptrdiff_t)d->pad_h) * (ptrdiff_t)W +
                             (ptrdiff_t)(j * d->dil_w) - (ptrdiff_t)d->pad_w;
                if (((t * cin_g) & 63) + cin_g > 64) fast = 0; /* a tap straddles two words */
            }
        for (n = 0; n < d->N; ++n)
            for (oh = 0; oh < OH; ++oh)
                for (ow = 0; ow < OW; ++ow) {
                    uint64_t *row = cols + ((n * OH + oh) * OW + ow) * lda;
                    const uint8_t *vt = valid + (oh * OW + ow) * taps;
                    const ptrdiff_t pix0 = (ptrdiff_t)((n * H + oh * d->stride_h) * W + ow * d->stride_w);
                    for (g = 0; g < G; ++g) {
                        const size_t soff = g * cin_g, sw = soff >> 6, sb = soff & 63;
                        uint64_t *dst = row + g * kwg;
                        if (fast) { /* each tap's chunk lands in one word: build the words in a register */
                            uint64_t cur = 0;
                            size_t wi = 0;
                            for (t = 0; t < taps; ++t) {
                                const size_t dbit = t * cin_g;
                                const uint64_t *src;
                                uint64_t v;
                                if ((dbit >> 6) != wi) {
                                    dst[wi] = cur;
                                    cur = 0;
                                    wi = dbit >> 6;
                                }
                                if (!vt[t]) continue;
                                src = pix + (size_t)(pix0 + tap_off[t]) * cw;
                                v = src[sw] >> sb;
                                if (sb && sb + cin_g > 64) v |= src[sw + 1] << (64 - sb);
                                cur |= (v & low) << (dbit & 63);
                            }
                            dst[wi] = cur;
                        } else {
                            for (t = 0; t < taps; ++t)
                                if (vt[t])
                                    bk_copy_bits(dst, t * cin_g, pix + (size_t)(pix0 + tap_off[t]) * cw, soff, cin_g);
                        }
                    }
                }
        free(tap_off);
    }
    /* 4. padding correction: a padded tap was counted as x = +1, so subtract sum_c w[oc][c][tap] there */
    if (any_pad) {
        corr = (int32_t *)calloc(mrows * d->Cout, sizeof(int32_t));
        tapsum = (int32_t *)malloc(d->Cout * taps * sizeof(int32_t));
        colw = (uint64_t *)malloc((kwg + 1) * sizeof(uint64_t));
        if (!corr || !tapsum || !colw) {
            rc = BK_ERR_NOMEM;
            goto done;
        }
        for (g = 0; g < d->groups; ++g) {
            const uint64_t *blk = d->w + g * bk_panel_words(cout_g, kwg);
            size_t oc, k;
            for (oc = 0; oc < cout_g; ++oc) {
                for (k = 0; k < kwg; ++k) colw[k] = blk[((oc / BK_NR) * kwg + k) * BK_NR + (oc % BK_NR)];
                colw[kwg] = 0;
                for (t = 0; t < taps; ++t) /* [tap][output channel]: the per-pixel sums below run along oc */
                    tapsum[t * d->Cout + g * cout_g + oc] =
                        (int32_t)cin_g - 2 * (int32_t)bk_pop_range(colw, t * cin_g, cin_g);
            }
        }
        for (oh = 0; oh < OH; ++oh)
            for (ow = 0; ow < OW; ++ow) {
                const uint8_t *vt = valid + (oh * OW + ow) * taps;
                int32_t *c0 = corr + (oh * OW + ow) * d->Cout; /* image 0's row; the others are copies */
                size_t oc;
                int border = 0;
                for (t = 0; t < taps; ++t) border |= !vt[t];
                if (!border) continue;
                for (t = 0; t < taps; ++t) /* sum over the padded taps, one contiguous row of Cout per tap */
                    if (!vt[t]) {
                        const int32_t *ts = tapsum + t * d->Cout;
                        for (oc = 0; oc < d->Cout; ++oc) c0[oc] += ts[oc];
                    }
                for (n = 1; n < d->N; ++n) memcpy(corr + ((n * OH + oh) * OW + ow) * d->Cout, c0, d->Cout * 4);
            }
    }
    /* 5. one GEMM per group into its output columns */
    if (d->out_kind == BK_OUT_BITS) memset(d->out, 0, mrows * bk_words(d->Cout) * sizeof(uint64_t));
    for (g = 0; g < d->groups; ++g) {
        bk_gemm_desc gd;
        memset(&gd, 0, sizeof(gd));
        gd.op = BK_OP_XOR;
        gd.a = cols + g * kwg;
        gd.M = mrows;
        gd.lda = lda;
        gd.planes = 1;
        gd.w = d->w + g * bk_panel_words(cout_g, kwg);
        gd.N = cout_g;
        gd.K = kg;
        gd.kw = kwg;
        gd.corr = corr ? corr + g * cout_g : NULL;
        gd.ldcorr = d->Cout;
        gd.out_kind = d->out_kind;
        gd.scale = d->scale ? d->scale + g * cout_g : NULL;
        gd.bias = d->bias ? d->bias + g * cout_g : NULL;
        gd.thr = d->thr ? d->thr + g * cout_g : NULL;
        gd.flip = d->flip ? d->flip + g * cout_g : NULL;
        if (d->out_kind == BK_OUT_BITS) {
            gd.out = (uint8_t *)d->out + g * cout_g / 8;
            gd.ldo = bk_words(d->Cout) * 8;
        } else if (d->out_kind == BK_OUT_F32) {
            gd.out = (float *)d->out + g * cout_g;
            gd.ldo = d->Cout;
        } else {
            gd.out = (int32_t *)d->out + g * cout_g;
            gd.ldo = d->Cout;
        }
        rc = bk_gemm(&gd, p, threads);
        if (rc) goto done;
    }
done:
    free(pix);
    free(cols);
    free(valid);
    free(corr);
    free(tapsum);
    free(colw);
    return rc;
}

/* ------------------------------------------------------------------ peak stream */
uint64_t bk_stream_xor_popcount(const uint64_t *a, const uint64_t *b, size_t n, size_t reps, int path) {
    bk_ops ops;
    if (bk_ops_for(path, &ops) < 0) return 0;
    return ops.stream(a, b, n, reps);
}

uint64_t bk_stream_variant(const char *variant, const uint64_t *a, const uint64_t *b, size_t n, size_t reps, int *ok) {
    *ok = 1;
    if (strcmp(variant, "portable") == 0) return bk_stream_scalar(a, b, n, reps);
#ifdef BK_X86
    if (strcmp(variant, "popcnt") == 0 && bk_cpu_has_avx2()) return bk_stream_popcnt(a, b, n, reps);
    if (strcmp(variant, "avx2-vpshufb") == 0 && bk_cpu_has_avx2()) return bk_stream_avx2_vec(a, b, n, reps);
    if (strcmp(variant, "avx2+popcnt") == 0 && bk_cpu_has_avx2()) return bk_stream_avx2(a, b, n, reps);
    if (strcmp(variant, "avx512-vpopcntq") == 0 && bk_cpu_has_avx512()) return bk_stream_avx512(a, b, n, reps);
#endif
#ifdef BK_ARM64
    if (strcmp(variant, "neon-cnt") == 0) return bk_stream_neon(a, b, n, reps);
#endif
    *ok = 0;
    return 0;
}
