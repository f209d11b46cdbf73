/* bk_trunk.c - whole fully binary transformer encoder layers in one call (the students' decoder trunk).
 *
 * The math is in bitkernels.h (bk_tlayer). Every binary product runs through the packed kernels of this core with
 * the caller's dispatch path: the linears through bk_linear_f32 (XOR GEMM, fused fl(fl(acc * rho) + b)), Q K^T
 * through bk_gemm XOR, the quantised attention times V through bk_gemm AND over the level planes. The real-valued
 * steps are written op by op in the order the deploy runtime's torch code runs them (one IEEE float32 operation
 * each, no FMA: the core is built with -ffp-contract=off), so outside the softmax (libm expf here, torch's own
 * vectorised exp there) the results are bit-equal to that runtime.
 *
 * The compute functions (bk_transformer_f32, bk_msmha_f32, bk_msgdc_f32) are compiled once per x86 dispatch path:
 * here as the portable build (suffix _portable), and in bk_trunk_avx2.c / bk_trunk_avx512.c, which include this file
 * under a target pragma (BK_TRUNK_CLONE, suffix _avx2 / _avx512), so that the compiler vectorises their elementwise
 * loops for the path's vector width. The loops are written without reassociation (every sum in its order, one IEEE
 * float32 operation per step, no FMA), so every build gives the same bits; the public entry points at the end of
 * the portable build pick the build of the resolved path.
 */
#ifndef BK_TRUNK_CLONE
#include "bk_internal.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#define BK_TRUNK_SUFFIX _portable
#endif
#define BK_TRUNK_CAT2(a, b) a##b
#define BK_TRUNK_CAT(a, b) BK_TRUNK_CAT2(a, b)
#define BK_TRUNK_NAME(name) BK_TRUNK_CAT(name, BK_TRUNK_SUFFIX)

/* u >= 0 ? u : a, as a bit select (branch-free: a float ?: with a multiply in one arm stays a mispredicted branch) */
static float bk_select_nonneg(float u, float a) {
    uint32_t ub, ab, m;
    float v;
    memcpy(&ub, &u, 4);
    memcpy(&ab, &a, 4);
    m = (uint32_t)0 - (uint32_t)(u >= 0.0f);
    ub = (ub & m) | (ab & ~m);
    memcpy(&v, &ub, 4);
    return v;
}

/* out (M, N) = RPReLU(bn(Lin x) + res): x (M, K) rows, res (M, P) read repeated along the N channels (res[i, j mod P];
 * P = N for a plain shortcut, P = d < N for the MLP's channel repeat). out must not alias x or res. */
static int bk_block_linear_run(const bk_block_linear *l, const float *x, size_t M, const float *res, size_t P,
                               float *out, int path) {
    size_t i, j, j0;
    const double t0 = bk_prof_start();
    const int rc = bk_linear_f32(x, M, l->K, (ptrdiff_t)l->K, l->offset, l->w, l->N, BK_OUT_F32, l->scale, l->bias,
                                 NULL, NULL, out, l->N, path, 1);
    bk_prof_stop(BK_PROF_LINEAR, t0);
    if (rc != BK_OK) return rc;
    if (P == 0 || l->N % P) return BK_ERR_ARG;
    for (i = 0; i < M; ++i) {
        const float *restrict r = res + i * P;
        for (j0 = 0; j0 < l->N; j0 += P) { /* channel j = j0 + j reads res[i, j] (no modulo in the inner loop) */
            float *restrict o = out + i * l->N + j0;
            const float *restrict s = l->bn_s + j0, *restrict t0 = l->bn_t + j0, *restrict g = l->gamma + j0;
            const float *restrict sl = l->slope + j0, *restrict z = l->zeta + j0;
            for (j = 0; j < P; ++j) {
                float t = o[j] * s[j]; /* folded BatchNorm: two roundings, as torch's x * s + t */
                float u;
                t = t + t0[j];
                t = t + r[j];          /* real shortcut */
                u = t - g[j];          /* RPReLU */
                o[j] = bk_select_nonneg(u, sl[j] * u) + z[j];
            }
        }
    }
    return BK_OK;
}

/* y (M, C) = y * s + m in place (LayerScale); nothing when s is NULL */
static void bk_layerscale(float *y, size_t M, size_t C, const float *s, const float *m) {
    size_t i, j;
    if (!s) return;
    for (i = 0; i < M; ++i)
        for (j = 0; j < C; ++j) {
            float v = y[i * C + j] * s[j];
            y[i * C + j] = v + m[j];
        }
}

/* out (M, C) = x * s + t (a folded BatchNorm on token rows) */
static void bk_affine_rows(const float *restrict x, size_t M, size_t C, const float *restrict s,
                           const float *restrict t, float *restrict out) {
    size_t i, j;
    for (i = 0; i < M; ++i)
        for (j = 0; j < C; ++j) {
            float v = x[i * C + j] * s[j];
            out[i * C + j] = v + t[j];
        }
}

/* Scratch of one layer's attention per (sequence, head): packed operands and the L x L / L x dh integer blocks. */
typedef struct {
    uint64_t *a, *wp;
    int32_t *S, *AV;
    float *P;
} bk_attn_scratch;

/* Binary attention of one layer on qb = q - thr_q, kb, vb (T, d), ctx (T, d) = alpha_h (lev sign(vb)) */
/* P = softmax(S / sqrt(dh)) per row of the L x L integer block S (max subtracted), then the quantizer's integer
 * levels, into P (L x L floats) */
static void bk_attn_levels(const bk_tlayer *l, size_t L, float sq, float alpha, float zp, const int32_t *S, float *P) {
    size_t i, j;
    for (i = 0; i < L; ++i) {
        float *p = P + i * L, mx, sum = 0.0f;
        for (j = 0; j < L; ++j) p[j] = (float)S[i * L + j] / sq;
        mx = p[0];
        for (j = 1; j < L; ++j) mx = p[j] > mx ? p[j] : mx;
        for (j = 0; j < L; ++j) {
            p[j] = expf(p[j] - mx);
            sum = sum + p[j];
        }
        for (j = 0; j < L; ++j) {
            float v = p[j] / sum;
            float lev;
            v = l->level_mult * v;
            v = v / alpha;
            v = v + zp;
            lev = nearbyintf(v); /* round half to even (the default rounding mode), as torch.round */
            lev = lev < 0.0f ? 0.0f : lev;
            p[j] = lev > (float)l->planes ? (float)l->planes : lev;
        }
    }
}

/* Short sequences (the decoder's 3 frame tokens): the per (sequence, head) GEMMs would be all call overhead, so
 * Q and K of every token and head are packed by one call each (rows (t, h) of dh bits) and the products are direct
 * loops over all sequences and heads at once: S_ij = dh - 2 popcount(q_i XOR k_j), then the levels of every block,
 * then AV_ic = sum_j lev_ij sign(v_jc) (lev_ij in {0 .. planes}): the same integers as the XOR and AND-plane GEMMs. */
#define BK_ATTN_DIRECT_L 8

static int bk_attention_short(const bk_tlayer *l, size_t B, size_t L, const float *qb, const float *kb,
                              const float *vb, float *ctx, int path) {
    const size_t d = l->d, H = l->heads, dh = l->d / l->heads, kwh = bk_words(dh), rows = B * L * H;
    const size_t blocks = B * H, LL = L * L;
    const float sq = (float)sqrt((double)dh); /* torch: scores / math.sqrt(dh), the scalar rounded to float32 */
    const size_t bytes = 2 * rows * kwh * sizeof(uint64_t) + blocks * LL * (sizeof(int32_t) + sizeof(float)) +
                         L * dh * sizeof(int32_t) + 8;
    uint64_t *qa = (uint64_t *)malloc(bytes);
    uint64_t *ka;
    int32_t *S, *acc;
    float *P;
    size_t b, h, i, j, c, wd;
    int rc;
    double t0 = bk_prof_start();
    if (!qa) return BK_ERR_NOMEM;
    ka = qa + rows * kwh, S = (int32_t *)(ka + rows * kwh), P = (float *)(S + blocks * LL);
    acc = (int32_t *)(P + blocks * LL);
    rc = bk_pack_rows_f32(qb, rows, dh, (ptrdiff_t)dh, 1, NULL, qa, kwh, path);
    if (rc == BK_OK) rc = bk_pack_rows_f32(kb, rows, dh, (ptrdiff_t)dh, 1, NULL, ka, kwh, path);
    if (rc != BK_OK) {
        free(qa);
        return rc;
    }
    for (b = 0; b < B; ++b)
        for (h = 0; h < H; ++h)
            for (i = 0; i < L; ++i)
                for (j = 0; j < L; ++j) {
                    const uint64_t *qr = qa + ((b * L + i) * H + h) * kwh, *kr = ka + ((b * L + j) * H + h) * kwh;
                    uint32_t pc = 0;
                    for (wd = 0; wd < kwh; ++wd) pc += BK_POP64(qr[wd] ^ kr[wd]);
                    S[(b * H + h) * LL + i * L + j] = (int32_t)dh - 2 * (int32_t)pc;
                }
    bk_prof_stop(BK_PROF_ATTN, t0);
    for (b = 0; b < B; ++b)
        for (h = 0; h < H; ++h)
            bk_attn_levels(l, L, sq, l->level_alpha[h], l->level_zp[h], S + (b * H + h) * LL, P + (b * H + h) * LL);
    t0 = bk_prof_start();
    for (b = 0; b < B; ++b)
        for (h = 0; h < H; ++h) {
            const float alpha = l->level_alpha[h], *lev = P + (b * H + h) * LL;
            for (i = 0; i < L; ++i) {
                int32_t *restrict a = acc + i * dh;
                float *restrict o = ctx + (b * L + i) * d + h * dh;
                for (c = 0; c < dh; ++c) a[c] = 0;
                for (j = 0; j < L; ++j) {
                    /* the level as the AND form's planes count it: #{p < planes: lev >= p + 1} (a NaN level is 0) */
                    int32_t q = 0, pl;
                    for (pl = 0; pl < l->planes; ++pl) q += lev[i * L + j] >= (float)(pl + 1);
                    const float *restrict vr = vb + (b * L + j) * d + h * dh;
                    for (c = 0; c < dh; ++c) a[c] += vr[c] < 0.0f ? -q : q;
                }
                for (c = 0; c < dh; ++c) o[c] = (float)a[c] * alpha;
            }
        }
    bk_prof_stop(BK_PROF_ATTN, t0);
    free(qa);
    return BK_OK;
}

static int bk_attention(const bk_tlayer *l, size_t B, size_t L, const float *qb, const float *kb, const float *vb,
                        float *ctx, const bk_attn_scratch *s, int path) {
    const size_t d = l->d, dh = l->d / l->heads, kwh = bk_words(dh), kwl = bk_words(L);
    const float sq = (float)sqrt((double)dh); /* torch: scores / math.sqrt(dh), the scalar rounded to float32 */
    size_t b, h, i, c;
    int rc;
    if (L <= BK_ATTN_DIRECT_L) return bk_attention_short(l, B, L, qb, kb, vb, ctx, path);
    for (b = 0; b < B; ++b)
        for (h = 0; h < l->heads; ++h) {
            const size_t base = b * L * d + h * dh; /* element (token b L + i, channel h dh + c) at base + i d + c */
            const float alpha = l->level_alpha[h], zp = l->level_zp[h];
            bk_gemm_desc g;
            double t0 = bk_prof_start();
            /* S = sign(Q) sign(K)^T: Q rows packed, K rows as panels; integer dot products over dh */
            rc = bk_pack_rows_f32(qb + base, L, dh, (ptrdiff_t)d, 1, NULL, s->a, kwh, path);
            if (rc != BK_OK) return rc;
            rc = bk_pack_panels_f32(kb + base, L, dh, (ptrdiff_t)d, 1, s->wp);
            if (rc != BK_OK) return rc;
            memset(&g, 0, sizeof(g));
            g.op = BK_OP_XOR, g.a = s->a, g.M = L, g.lda = kwh, g.planes = 1, g.w = s->wp, g.N = L, g.K = dh;
            g.kw = kwh, g.out_kind = BK_OUT_INT32, g.out = s->S, g.ldo = L;
            rc = bk_gemm(&g, path, 1);
            bk_prof_stop(BK_PROF_ATTN, t0);
            if (rc != BK_OK) return rc;
            bk_attn_levels(l, L, sq, alpha, zp, s->S, s->P);
            /* AV = lev sign(V): levels split into {0,1} planes (rows), V columns (channels) as panels over tokens */
            t0 = bk_prof_start();
            rc = bk_pack_levels_f32(s->P, L, L, (ptrdiff_t)L, 1, l->planes, s->a, kwl, L * kwl);
            if (rc != BK_OK) return rc;
            rc = bk_pack_panels_f32(vb + base, dh, L, 1, (ptrdiff_t)d, s->wp);
            if (rc != BK_OK) return rc;
            memset(&g, 0, sizeof(g));
            g.op = BK_OP_AND, g.a = s->a, g.M = L, g.lda = kwl, g.planes = l->planes, g.plane_stride = L * kwl;
            g.w = s->wp, g.N = dh, g.K = L, g.kw = kwl, g.out_kind = BK_OUT_INT32, g.out = s->AV, g.ldo = dh;
            rc = bk_gemm(&g, path, 1);
            bk_prof_stop(BK_PROF_ATTN, t0);
            if (rc != BK_OK) return rc;
            for (i = 0; i < L; ++i)
                for (c = 0; c < dh; ++c) ctx[base + i * d + c] = (float)s->AV[i * dh + c] * alpha;
        }
    return BK_OK;
}

static int bk_tlayer_valid(const bk_tlayer *l) {
    const bk_block_linear *lin[6];
    size_t i;
    if (!l || l->d == 0 || l->heads == 0 || l->d % l->heads || l->ffn == 0 || l->ffn % l->d) return 0;
    if (l->planes < 1 || l->planes > 8 || !(l->level_mult > 0.0f)) return 0;
    if (!l->n1_s || !l->n1_t || !l->n2_s || !l->n2_t || !l->thr_q || !l->thr_k || !l->thr_v) return 0;
    if (!l->level_alpha || !l->level_zp || !l->ctx_s || !l->ctx_t || !l->ctx_gamma || !l->ctx_slope || !l->ctx_zeta)
        return 0;
    if ((l->ls_attn_s == NULL) != (l->ls_attn_m == NULL) || (l->ls_mlp_s == NULL) != (l->ls_mlp_m == NULL)) return 0;
    lin[0] = &l->q, lin[1] = &l->k, lin[2] = &l->v, lin[3] = &l->o, lin[4] = &l->fc1, lin[5] = &l->fc2;
    for (i = 0; i < 6; ++i) {
        const bk_block_linear *b = lin[i];
        const size_t k = i == 5 ? l->ffn : l->d, n = i == 4 ? l->ffn : l->d;
        if (b->K != k || b->N != n || !b->w || !b->scale || !b->bn_s || !b->bn_t || !b->gamma || !b->slope ||
            !b->zeta)
            return 0;
    }
    return 1;
}

#ifndef BK_TRUNK_CLONE
size_t bk_tlayer_tap_floats(const bk_tlayer *layers, size_t n_layers, size_t T) {
    size_t i, n = 0;
    for (i = 0; i < n_layers; ++i) n += T * (3 * layers[i].d + layers[i].ffn);
    return n;
}
#endif

/* Scratch of a run: float rows for the attention's sequences (rows_att) and for the tokens (T), attention blocks. */
typedef struct {
    float *n, *q, *k, *v, *qb, *kb, *vb, *c; /* rows_att x d */
    float *o, *pool, *m, *sh, *n2;           /* T x d */
    float *h;                                /* T x F */
    bk_attn_scratch s;
    float *mem;
    uint64_t *wmem;
} bk_work;

/* sizes: the widest layer and the longest sequence decide */
static int bk_work_alloc(bk_work *w, const bk_tlayer *const *ls, size_t n_layers, size_t rows_att, size_t T,
                         size_t L) {
    size_t li, dmax = 0, fmax = 0, dhmax = 0, kw_att = 0, panel_att = 0, floats, words;
    for (li = 0; li < n_layers; ++li) {
        const bk_tlayer *l = ls[li];
        const size_t dh = l->d / l->heads;
        const size_t a1 = L * bk_words(dh), a2 = (size_t)l->planes * L * bk_words(L);
        const size_t w1 = bk_panel_words(L, bk_words(dh)), w2 = bk_panel_words(dh, bk_words(L));
        dmax = l->d > dmax ? l->d : dmax, fmax = l->ffn > fmax ? l->ffn : fmax, dhmax = dh > dhmax ? dh : dhmax;
        kw_att = a1 > kw_att ? a1 : kw_att, kw_att = a2 > kw_att ? a2 : kw_att;
        panel_att = w1 > panel_att ? w1 : panel_att, panel_att = w2 > panel_att ? w2 : panel_att;
    }
    floats = 8 * rows_att * dmax + 5 * T * dmax + T * fmax + L * L + 8;
    words = kw_att + panel_att + 2;
    w->mem = (float *)malloc(floats * sizeof(float));
    w->wmem = (uint64_t *)malloc(words * sizeof(uint64_t) + (L * L + L * dhmax + 2) * sizeof(int32_t));
    if (!w->mem || !w->wmem) {
        free(w->mem), free(w->wmem);
        return BK_ERR_NOMEM;
    }
    w->n = w->mem, w->q = w->n + rows_att * dmax, w->k = w->q + rows_att * dmax, w->v = w->k + rows_att * dmax;
    w->qb = w->v + rows_att * dmax, w->kb = w->qb + rows_att * dmax, w->vb = w->kb + rows_att * dmax;
    w->c = w->vb + rows_att * dmax, w->o = w->c + rows_att * dmax, w->pool = w->o + T * dmax;
    w->m = w->pool + T * dmax, w->sh = w->m + T * dmax, w->n2 = w->sh + T * dmax, w->h = w->n2 + T * dmax;
    w->s.P = w->h + T * fmax;
    w->s.a = w->wmem, w->s.wp = w->wmem + kw_att + 1;
    w->s.S = (int32_t *)(w->wmem + words), w->s.AV = w->s.S + L * L;
    return BK_OK;
}

static void bk_work_free(bk_work *w) { free(w->mem), free(w->wmem); }

/* Binary self-attention of layer l on w->n (Bs sequences of L rows): q, k, v = RPReLU(BN(Lin n) + n), the binary
 * Q K^T, softmax, levels, A V, and c = RPReLU_c((((C * s + t) + q) + k) + v) into w->c. */
static int bk_attn_core(const bk_tlayer *l, size_t Bs, size_t L, bk_work *w, int p) {
    const size_t R = Bs * L, d = l->d;
    size_t i, j;
    int rc;
    if ((rc = bk_block_linear_run(&l->q, w->n, R, w->n, d, w->q, p)) != BK_OK) return rc;
    if ((rc = bk_block_linear_run(&l->k, w->n, R, w->n, d, w->k, p)) != BK_OK) return rc;
    if ((rc = bk_block_linear_run(&l->v, w->n, R, w->n, d, w->v, p)) != BK_OK) return rc;
    { /* the sign thresholds of Q, K, V (x - beta, packed as bit = value < 0); restrict: the loops vectorize */
        const float *restrict q = w->q, *restrict k = w->k, *restrict v = w->v;
        const float *restrict tq = l->thr_q, *restrict tk = l->thr_k, *restrict tv = l->thr_v;
        float *restrict qb = w->qb, *restrict kb = w->kb, *restrict vb = w->vb;
        for (i = 0; i < R * d; i += d) { /* one loop per array: each vectorises */
            for (j = 0; j < d; ++j) qb[i + j] = q[i + j] - tq[j];
            for (j = 0; j < d; ++j) kb[i + j] = k[i + j] - tk[j];
            for (j = 0; j < d; ++j) vb[i + j] = v[i + j] - tv[j];
        }
    }
    if ((rc = bk_attention(l, Bs, L, w->qb, w->kb, w->vb, w->c, &w->s, p)) != BK_OK) return rc;
    {
        const float *restrict q = w->q, *restrict k = w->k, *restrict v = w->v, *restrict cs = l->ctx_s;
        const float *restrict ct = l->ctx_t, *restrict cg = l->ctx_gamma, *restrict csl = l->ctx_slope;
        const float *restrict cz = l->ctx_zeta;
        float *restrict c = w->c;
        for (i = 0; i < R; ++i)
            for (j = 0; j < d; ++j) {
                const size_t e = i * d + j;
                float t = c[e] * cs[j], u;
                t = t + ct[j];
                t = t + q[e];
                t = t + k[e];
                t = t + v[e];
                u = t - cg[j];
                c[e] = bk_select_nonneg(u, csl[j] * u) + cz[j];
            }
    }
    return BK_OK;
}

/* The binary MLP on n (T rows of d) into o: h = RPReLU(BN(fc1 n) + repeat_r(n)) (into h, T x F);
 * o = LS(RPReLU(BN(fc2 h) + mean_r(h))) (pool: T x d scratch) */
static int bk_mlp_core(const bk_block_linear *fc1, const bk_block_linear *fc2, const float *ls_s, const float *ls_m,
                       const float *n, size_t T, float *h, float *pool, float *o, int p) {
    const size_t d = fc1->K, F = fc1->N, r = F / d;
    size_t i, j, u;
    int rc;
    if ((rc = bk_block_linear_run(fc1, n, T, n, d, h, p)) != BK_OK) return rc;
    /* pool[i, j] = (((h[i, j r] + h[i, j r + 1]) + ...) + h[i, j r + r - 1]) / r; the models' ratios 2, 4 and 8 with
     * a constant stride, so that the loop over j vectorises (the same sums in the same order) */
#define BK_POOL_RATIO(R)                                                                                              \
    for (i = 0; i < T; ++i)                                                                                           \
        for (j = 0; j < d; ++j) {                                                                                     \
            const float *hr = h + i * F + j * (R);                                                                    \
            float sum = hr[0];                                                                                        \
            for (u = 1; u < (R); ++u) sum = sum + hr[u];                                                              \
            pool[i * d + j] = sum / (float)(R);                                                                       \
        }
    switch (r) {
    case 2: BK_POOL_RATIO(2) break;
    case 4: BK_POOL_RATIO(4) break;
    case 8: BK_POOL_RATIO(8) break;
    default: BK_POOL_RATIO(r) break;
    }
#undef BK_POOL_RATIO
    if ((rc = bk_block_linear_run(fc2, h, T, pool, d, o, p)) != BK_OK) return rc;
    bk_layerscale(o, T, d, ls_s, ls_m);
    return BK_OK;
}

static int bk_mlp(const bk_tlayer *l, const float *n, size_t T, bk_work *w, int p) {
    return bk_mlp_core(&l->fc1, &l->fc2, l->ls_mlp_s, l->ls_mlp_m, n, T, w->h, w->pool, w->o, p);
}

/* x = (x + o) + shifts(n): the circular depthwise 1 x taps conv along W of n (B H W rows of d), none when taps = 0.
 * Per channel acc = sum_t w[c, t] n[i, (j + t - R) mod W] in t order, then y = (x + o) + (acc + b). The loops run
 * channel-innermost (weights transposed to (taps, d) once) so that they vectorize. */
static int bk_add_shifts(float *x, const float *o, const float *n, size_t B, size_t H, size_t W, size_t d,
                         size_t taps, const float *sw, const float *sb) {
    const size_t R = taps ? (taps - 1) / 2 : 0;
    size_t b, i, j, c, t;
    float *wt = NULL, *acc = NULL;
    if (taps) {
        wt = (float *)malloc((taps + 1) * d * sizeof(float));
        if (!wt) return BK_ERR_NOMEM;
        acc = wt + taps * d;
        for (c = 0; c < d; ++c)
            for (t = 0; t < taps; ++t) wt[t * d + c] = sw[c * taps + t];
    }
    for (b = 0; b < B; ++b)
        for (i = 0; i < H; ++i)
            for (j = 0; j < W; ++j) {
                float *xr = x + ((b * H + i) * W + j) * d;
                const float *orow = o + ((b * H + i) * W + j) * d;
                if (!taps) {
                    for (c = 0; c < d; ++c) xr[c] = xr[c] + orow[c];
                    continue;
                }
                for (c = 0; c < d; ++c) acc[c] = 0.0f;
                for (t = 0; t < taps; ++t) {
                    const float *nr = n + ((b * H + i) * W + (j + W + t - R) % W) * d; /* circular (R <= W) */
                    const float *wr = wt + t * d;
                    for (c = 0; c < d; ++c) acc[c] = acc[c] + wr[c] * nr[c];
                }
                for (c = 0; c < d; ++c) {
                    const float y = xr[c] + orow[c];
                    xr[c] = y + (acc[c] + sb[c]);
                }
            }
    free(wt);
    return BK_OK;
}

int BK_TRUNK_NAME(bk_transformer_f32)(const bk_tlayer *layers, size_t n_layers, float *x, size_t B, size_t L,
                                      float *taps, int path) {
    const size_t T = B * L;
    const bk_tlayer *ls[256];
    size_t li, i;
    bk_work w;
    int rc = BK_OK;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    if (!layers || !x || L == 0 || n_layers > 256) return BK_ERR_ARG;
    for (li = 0; li < n_layers; ++li) {
        if (!bk_tlayer_valid(&layers[li]) || layers[li].d != layers[0].d) return BK_ERR_ARG;
        ls[li] = &layers[li];
    }
    if (T == 0 || n_layers == 0) return BK_OK;
    if ((rc = bk_work_alloc(&w, ls, n_layers, T, T, L)) != BK_OK) return rc;
    for (li = 0; li < n_layers && rc == BK_OK; ++li) {
        const bk_tlayer *l = &layers[li];
        const size_t d = l->d;
        float *tap = taps ? taps + bk_tlayer_tap_floats(layers, li, T) : NULL;
        /* attention branch: x += LS(RPReLU(BN(Lin_o c) + c)), c = attention(norm1(x)) */
        bk_affine_rows(x, T, d, l->n1_s, l->n1_t, w.n);
        if ((rc = bk_attn_core(l, B, L, &w, p)) != BK_OK) break;
        if ((rc = bk_block_linear_run(&l->o, w.c, T, w.c, d, w.o, p)) != BK_OK) break;
        bk_layerscale(w.o, T, d, l->ls_attn_s, l->ls_attn_m);
        if (tap) {
            memcpy(tap, w.n, T * d * sizeof(float));
            memcpy(tap + T * d, w.c, T * d * sizeof(float));
        }
        for (i = 0; i < T * d; ++i) x[i] = x[i] + w.o[i];
        /* MLP branch: x += MLP(norm2(x)) */
        bk_affine_rows(x, T, d, l->n2_s, l->n2_t, w.n2);
        if ((rc = bk_mlp(l, w.n2, T, &w, p)) != BK_OK) break;
        if (tap) {
            memcpy(tap + 2 * T * d, w.n2, T * d * sizeof(float));
            memcpy(tap + 3 * T * d, w.h, T * l->ffn * sizeof(float));
        }
        for (i = 0; i < T * d; ++i) x[i] = x[i] + w.o[i];
    }
    bk_work_free(&w);
    return rc;
}

/* ------------------------------------------------------------------ BHViT's MSMHA blocks */
static int bk_msmha_valid(const bk_msmha *b) {
    if (!b || !bk_tlayer_valid(&b->t) || b->H == 0 || b->W == 0 || b->wh == 0 || b->ww == 0) return 0;
    if (b->H % b->wh || b->W % b->ww || !b->a1 || !b->ln_g || !b->ln_b || !b->parm) return 0;
    if (b->shift_taps && (!(b->shift_taps & 1) || !b->shift_w || !b->shift_b || (b->shift_taps - 1) / 2 > b->W))
        return 0;
    return 1;
}

static size_t bk_msmha_windows(const bk_msmha *b) { return (b->H / b->wh) * (b->W / b->ww); }

#ifndef BK_TRUNK_CLONE
size_t bk_msmha_tap_floats(const bk_msmha *blocks, size_t n_blocks, size_t B) {
    size_t i, n = 0;
    for (i = 0; i < n_blocks; ++i) {
        const bk_msmha *b = &blocks[i];
        const size_t nw = bk_msmha_windows(b), L = b->wh * b->ww + nw, T = B * b->H * b->W;
        n += B * nw * L * b->t.d + T * (2 * b->t.d + b->t.ffn);
    }
    return n;
}
#endif

/* torch's nearest-neighbour source index (upsample_nearest2d without scales) for output index o */
static size_t bk_nearest(size_t o, size_t in, size_t out) {
    size_t s;
    if (out == in) return o;
    if (out == 2 * in) return o >> 1;
    s = (size_t)floorf((float)o * ((float)in / (float)out));
    return s < in - 1 ? s : in - 1;
}

/* Token LayerNorm of one row of C values: mean and biased variance accumulated in double, then torch's form
 * y = (x * rstd + (-rstd * mean)) * g + b in float32 (torch accumulates its moments differently: equal to ~1 ulp). */
static void bk_ln_row(const float *x, size_t C, const float *g, const float *b, float eps, float *y) {
    double mean = 0.0, var = 0.0;
    float rstd, shift;
    size_t c;
    for (c = 0; c < C; ++c) mean += x[c];
    mean /= (double)C;
    for (c = 0; c < C; ++c) var += ((double)x[c] - mean) * ((double)x[c] - mean);
    var /= (double)C;
    rstd = (float)(1.0 / sqrt(var + (double)eps));
    shift = -rstd * (float)mean;
    for (c = 0; c < C; ++c) {
        float v = x[c] * rstd;
        v = v + shift;
        v = v * g[c];
        y[c] = v + b[c];
    }
}

int BK_TRUNK_NAME(bk_msmha_f32)(const bk_msmha *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path) {
    const bk_tlayer *ls[256];
    size_t bi, rows_att = 0, T = 0, Lmax = 0, i;
    bk_work w;
    int rc = BK_OK;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    if (!blocks || !x || n_blocks > 256) return BK_ERR_ARG;
    for (bi = 0; bi < n_blocks; ++bi) {
        const bk_msmha *b = &blocks[bi];
        size_t nw, L;
        if (!bk_msmha_valid(b) || b->t.d != blocks[0].t.d || b->H != blocks[0].H || b->W != blocks[0].W)
            return BK_ERR_ARG;
        nw = bk_msmha_windows(b), L = b->wh * b->ww + nw;
        ls[bi] = &b->t;
        rows_att = B * nw * L > rows_att ? B * nw * L : rows_att;
        Lmax = L > Lmax ? L : Lmax;
    }
    if (B == 0 || n_blocks == 0) return BK_OK;
    T = B * blocks[0].H * blocks[0].W;
    if ((rc = bk_work_alloc(&w, ls, n_blocks, rows_att, T, Lmax)) != BK_OK) return rc;
    for (bi = 0; bi < n_blocks && rc == BK_OK; ++bi) {
        const bk_msmha *blk = &blocks[bi];
        const bk_tlayer *l = &blk->t;
        const size_t d = l->d, H = blk->H, W = blk->W, wh = blk->wh, ww = blk->ww, nx = W / ww, nw = nx * (H / wh);
        const size_t nloc = wh * ww, L = nloc + nw, HW = H * W;
        float *tap = taps ? taps + bk_msmha_tap_floats(blocks, bi, B) : NULL;
        size_t b, gi, wi, a, c, j;
        /* n = norm1(x) (T x d, in w.m for now) */
        bk_affine_rows(x, T, d, l->n1_s, l->n1_t, w.m);
        /* sequences (B nW of L rows) = the window's tokens (row-major in the window), then the nW global tokens
         * g = a1 * MaxPool(n) + (1 - a1) * AvgPool(n) of the image; every row LayerNormed into w.n */
        for (b = 0; b < B; ++b) {
            float *glob = w.o; /* nW x d scratch */
            for (gi = 0; gi < nw; ++gi) {
                const size_t y0 = (gi / nx) * wh, x0 = (gi % nx) * ww;
                for (c = 0; c < d; ++c) {
                    float mx = w.m[(b * HW + y0 * W + x0) * d + c], sum = 0.0f, avg, one_a;
                    for (a = 0; a < wh; ++a)
                        for (j = 0; j < ww; ++j) {
                            const float v = w.m[(b * HW + (y0 + a) * W + x0 + j) * d + c];
                            mx = v > mx ? v : mx; /* max_pool2d (no NaN here) */
                            sum = sum + v;        /* avg_pool2d: row-major sum over the window, then / count */
                        }
                    avg = sum / (float)nloc;
                    one_a = 1.0f - blk->a1[c];
                    glob[gi * d + c] = blk->a1[c] * mx + one_a * avg; /* two products, then the sum */
                }
            }
            for (wi = 0; wi < nw; ++wi) {
                const size_t y0 = (wi / nx) * wh, x0 = (wi % nx) * ww, s0 = (b * nw + wi) * L;
                for (a = 0; a < wh; ++a)
                    for (j = 0; j < ww; ++j)
                        bk_ln_row(w.m + (b * HW + (y0 + a) * W + x0 + j) * d, d, blk->ln_g, blk->ln_b,
                                         blk->ln_eps, w.n + (s0 + a * ww + j) * d);
                for (gi = 0; gi < nw; ++gi)
                    bk_ln_row(glob + gi * d, d, blk->ln_g, blk->ln_b, blk->ln_eps, w.n + (s0 + nloc + gi) * d);
            }
        }
        if ((rc = bk_attn_core(l, B * nw, L, &w, p)) != BK_OK) break;
        /* back to the grid: m = parm * local + (1 - parm) * up(g), g = the global outputs averaged over windows */
        for (b = 0; b < B; ++b) {
            float *g = w.o; /* nW x d: mean over the windows of global token gi's output */
            for (gi = 0; gi < nw; ++gi)
                for (c = 0; c < d; ++c) {
                    float sum = w.c[((b * nw + 0) * L + nloc + gi) * d + c];
                    for (wi = 1; wi < nw; ++wi) sum = sum + w.c[((b * nw + wi) * L + nloc + gi) * d + c];
                    g[gi * d + c] = sum / (float)nw;
                }
            for (i = 0; i < H; ++i)
                for (j = 0; j < W; ++j) {
                    const size_t win = (i / wh) * nx + j / ww, pos = (i % wh) * ww + j % ww;
                    const size_t gsrc = bk_nearest(i, H / wh, H) * nx + bk_nearest(j, W / ww, W);
                    const float *loc = w.c + ((b * nw + win) * L + pos) * d, *gv = g + gsrc * d;
                    float *out = w.m + (b * HW + i * W + j) * d;
                    for (c = 0; c < d; ++c) {
                        const float one_p = 1.0f - blk->parm[c];
                        out[c] = blk->parm[c] * loc[c] + one_p * gv[c];
                    }
                }
        }
        /* x += LS(RPReLU(BN(Lin_o m) + m)) */
        if ((rc = bk_block_linear_run(&l->o, w.m, T, w.m, d, w.o, p)) != BK_OK) break;
        bk_layerscale(w.o, T, d, l->ls_attn_s, l->ls_attn_m);
        if (tap) {
            memcpy(tap, w.n, B * nw * L * d * sizeof(float));
            memcpy(tap + B * nw * L * d, w.m, T * d * sizeof(float));
            tap += B * nw * L * d + T * d;
        }
        for (i = 0; i < T * d; ++i) x[i] = x[i] + w.o[i];
        /* n2 = norm2(x); x = (x + MLP(n2)) + shifts(n2), shifts = the circular depthwise 1 x (2R + 1) conv along W */
        bk_affine_rows(x, T, d, l->n2_s, l->n2_t, w.n2);
        if ((rc = bk_mlp(l, w.n2, T, &w, p)) != BK_OK) break;
        if (tap) {
            memcpy(tap, w.n2, T * d * sizeof(float));
            memcpy(tap + T * d, w.h, T * l->ffn * sizeof(float));
        }
        rc = bk_add_shifts(x, w.o, w.n2, B, H, W, d, blk->shift_taps, blk->shift_w, blk->shift_b);
    }
    bk_work_free(&w);
    return rc;
}

#ifndef BK_TRUNK_CLONE
/* ------------------------------------------------------------------ flat description */
static int bk_tl_floats(int64_t off, size_t len, const float *f, size_t nf, int optional, const float **out) {
    if (off < 0) {
        *out = NULL;
        return optional;
    }
    if ((uint64_t)off > nf || len > nf - (size_t)off) return 0;
    *out = f + off;
    return 1;
}

/* one binary linear's BK_LIN_FIELDS values e -> *b for a K -> N layer (packed weights and every vector range
 * checked); 1 on success */
static int bk_linear_parse(const int64_t *e, size_t K, size_t N, const float *f, size_t nf, const uint64_t *w,
                           size_t nw, bk_block_linear *b) {
    const size_t nwords = bk_panel_words(N, bk_words(K));
    int ok = 1;
    b->N = N, b->K = K;
    if (e[BK_LIN_W] < 0 || (uint64_t)e[BK_LIN_W] > nw || nwords > nw - (size_t)e[BK_LIN_W]) return 0;
    b->w = w + e[BK_LIN_W];
    ok &= bk_tl_floats(e[BK_LIN_OFFSET], K, f, nf, 1, &b->offset);
    ok &= bk_tl_floats(e[BK_LIN_SCALE], N, f, nf, 0, &b->scale);
    ok &= bk_tl_floats(e[BK_LIN_BIAS], N, f, nf, 1, &b->bias);
    ok &= bk_tl_floats(e[BK_LIN_BNS], N, f, nf, 0, &b->bn_s);
    ok &= bk_tl_floats(e[BK_LIN_BNT], N, f, nf, 0, &b->bn_t);
    ok &= bk_tl_floats(e[BK_LIN_GAMMA], N, f, nf, 0, &b->gamma);
    ok &= bk_tl_floats(e[BK_LIN_SLOPE], N, f, nf, 0, &b->slope);
    ok &= bk_tl_floats(e[BK_LIN_ZETA], N, f, nf, 0, &b->zeta);
    return ok;
}

/* one layer's BK_TL_FIELDS values -> *l (every range checked) */
static int bk_tlayer_parse(const int64_t *t, const float *f, size_t nf, const uint64_t *w, size_t nw, bk_tlayer *l) {
    bk_block_linear *lin[6];
    size_t d, heads, F, i;
    int ok = 1;
    if (t[BK_TL_D] <= 0 || t[BK_TL_HEADS] <= 0 || t[BK_TL_FFN] <= 0 || t[BK_TL_PLANES] < 1 || t[BK_TL_PLANES] > 8 ||
        (t[BK_TL_MULT] != 1 && t[BK_TL_MULT] != 3))
        return BK_ERR_ARG;
    memset(l, 0, sizeof(*l));
    d = (size_t)t[BK_TL_D], heads = (size_t)t[BK_TL_HEADS], F = (size_t)t[BK_TL_FFN];
    if (d % heads || F % d) return BK_ERR_ARG;
    l->d = d, l->heads = heads, l->ffn = F, l->planes = (int)t[BK_TL_PLANES];
    l->level_mult = (float)t[BK_TL_MULT];
    ok &= bk_tl_floats(t[BK_TL_N1S], d, f, nf, 0, &l->n1_s) & bk_tl_floats(t[BK_TL_N1T], d, f, nf, 0, &l->n1_t);
    ok &= bk_tl_floats(t[BK_TL_N2S], d, f, nf, 0, &l->n2_s) & bk_tl_floats(t[BK_TL_N2T], d, f, nf, 0, &l->n2_t);
    ok &= bk_tl_floats(t[BK_TL_THRQ], d, f, nf, 0, &l->thr_q) & bk_tl_floats(t[BK_TL_THRK], d, f, nf, 0, &l->thr_k);
    ok &= bk_tl_floats(t[BK_TL_THRV], d, f, nf, 0, &l->thr_v);
    ok &= bk_tl_floats(t[BK_TL_ALPHA], heads, f, nf, 0, &l->level_alpha);
    ok &= bk_tl_floats(t[BK_TL_ZP], heads, f, nf, 0, &l->level_zp);
    ok &= bk_tl_floats(t[BK_TL_CS], d, f, nf, 0, &l->ctx_s) & bk_tl_floats(t[BK_TL_CT], d, f, nf, 0, &l->ctx_t);
    ok &= bk_tl_floats(t[BK_TL_CG], d, f, nf, 0, &l->ctx_gamma);
    ok &= bk_tl_floats(t[BK_TL_CSL], d, f, nf, 0, &l->ctx_slope);
    ok &= bk_tl_floats(t[BK_TL_CZ], d, f, nf, 0, &l->ctx_zeta);
    ok &= bk_tl_floats(t[BK_TL_LSAS], d, f, nf, 1, &l->ls_attn_s);
    ok &= bk_tl_floats(t[BK_TL_LSAM], d, f, nf, 1, &l->ls_attn_m);
    ok &= bk_tl_floats(t[BK_TL_LSMS], d, f, nf, 1, &l->ls_mlp_s);
    ok &= bk_tl_floats(t[BK_TL_LSMM], d, f, nf, 1, &l->ls_mlp_m);
    lin[0] = &l->q, lin[1] = &l->k, lin[2] = &l->v, lin[3] = &l->o, lin[4] = &l->fc1, lin[5] = &l->fc2;
    for (i = 0; i < 6 && ok; ++i)
        ok &= bk_linear_parse(t + BK_TL_LIN + i * BK_LIN_FIELDS, i == 5 ? F : d, i == 4 ? F : d, f, nf, w, nw, lin[i]);
    return ok && bk_tlayer_valid(l) ? BK_OK : BK_ERR_ARG;
}

int bk_tlayers_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                          size_t nw, bk_tlayer *out, size_t max_layers, size_t *n_layers) {
    size_t li;
    if (!table || n_table < 2 || !out || !n_layers) return BK_ERR_ARG;
    if (table[0] < 0 || (uint64_t)table[0] > max_layers || table[1] != BK_TL_FIELDS) return BK_ERR_ARG;
    if (n_table < 2 + (size_t)table[0] * BK_TL_FIELDS) return BK_ERR_ARG;
    *n_layers = 0;
    for (li = 0; li < (size_t)table[0]; ++li) {
        const int rc = bk_tlayer_parse(table + 2 + li * BK_TL_FIELDS, f, nf, w, nw, &out[li]);
        if (rc != BK_OK) return rc;
        *n_layers = li + 1;
    }
    return BK_OK;
}

int bk_msmha_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                        size_t nw, bk_msmha *out, size_t max_blocks, size_t *n_blocks) {
    size_t bi;
    if (!table || n_table < 2 || !out || !n_blocks) return BK_ERR_ARG;
    if (table[0] < 0 || (uint64_t)table[0] > max_blocks || table[1] != BK_MS_FIELDS) return BK_ERR_ARG;
    if (n_table < 2 + (size_t)table[0] * BK_MS_FIELDS) return BK_ERR_ARG;
    *n_blocks = 0;
    for (bi = 0; bi < (size_t)table[0]; ++bi) {
        const int64_t *t = table + 2 + bi * BK_MS_FIELDS, *e = t + BK_TL_FIELDS;
        bk_msmha *b = &out[bi];
        const float *eps = NULL;
        size_t d;
        int ok = 1, rc;
        memset(b, 0, sizeof(*b));
        if ((rc = bk_tlayer_parse(t, f, nf, w, nw, &b->t)) != BK_OK) return rc;
        d = b->t.d;
        if (e[BK_MS_H] <= 0 || e[BK_MS_W] <= 0 || e[BK_MS_WH] <= 0 || e[BK_MS_WW] <= 0 || e[BK_MS_SHIFT_TAPS] < 0)
            return BK_ERR_ARG;
        b->H = (size_t)e[BK_MS_H], b->W = (size_t)e[BK_MS_W], b->wh = (size_t)e[BK_MS_WH];
        b->ww = (size_t)e[BK_MS_WW], b->shift_taps = (size_t)e[BK_MS_SHIFT_TAPS];
        ok &= bk_tl_floats(e[BK_MS_A1], d, f, nf, 0, &b->a1) & bk_tl_floats(e[BK_MS_PARM], d, f, nf, 0, &b->parm);
        ok &= bk_tl_floats(e[BK_MS_LNG], d, f, nf, 0, &b->ln_g) & bk_tl_floats(e[BK_MS_LNB], d, f, nf, 0, &b->ln_b);
        ok &= bk_tl_floats(e[BK_MS_LNEPS], 1, f, nf, 0, &eps);
        if (b->shift_taps) {
            ok &= bk_tl_floats(e[BK_MS_SHIFT_W], d * b->shift_taps, f, nf, 0, &b->shift_w);
            ok &= bk_tl_floats(e[BK_MS_SHIFT_B], d, f, nf, 0, &b->shift_b);
        }
        if (!ok) return BK_ERR_ARG;
        b->ln_eps = *eps;
        if (!bk_msmha_valid(b)) return BK_ERR_ARG;
        *n_blocks = bi + 1;
    }
    return BK_OK;
}

#endif

/* ------------------------------------------------------------------ BHViT's MSGDC blocks */
static int bk_msgdc_valid(const bk_msgdc *g) {
    size_t i;
    if (!g || g->d == 0 || g->H == 0 || g->W == 0 || g->groups == 0 || g->d % g->groups || g->n_dil < 1 ||
        g->n_dil > BK_GC_MAX_DIL)
        return 0;
    if (!g->n1_s || !g->n1_t || !g->thr || !g->mn_s || !g->mn_t || !g->n2_s || !g->n2_t) return 0;
    if ((g->ls_mlp_s == NULL) != (g->ls_mlp_m == NULL)) return 0;
    if (g->shift_taps && (!(g->shift_taps & 1) || !g->shift_w || !g->shift_b || (g->shift_taps - 1) / 2 > g->W))
        return 0;
    for (i = 0; i < g->n_dil; ++i)
        if (g->dil[i] < 1 || g->dil[i] > g->W || !g->conv_w[i] || !g->conv_scale[i] || !g->gamma[i] ||
            !g->slope[i] || !g->zeta[i])
            return 0;
    return g->fc1.K == g->d && g->fc2.N == g->d && g->fc1.N == g->fc2.K && g->fc1.N % g->d == 0 && g->fc1.w &&
           g->fc2.w && g->fc1.scale && g->fc2.scale && g->fc1.bn_s && g->fc2.bn_s && g->fc1.bn_t && g->fc2.bn_t &&
           g->fc1.gamma && g->fc2.gamma && g->fc1.slope && g->fc2.slope && g->fc1.zeta && g->fc2.zeta;
}

#ifndef BK_TRUNK_CLONE
size_t bk_msgdc_tap_floats(const bk_msgdc *blocks, size_t n_blocks, size_t B) {
    size_t i, n = 0;
    for (i = 0; i < n_blocks; ++i) n += B * blocks[i].H * blocks[i].W * (2 * blocks[i].d + blocks[i].fc1.N);
    return n;
}
#endif

int BK_TRUNK_NAME(bk_msgdc_f32)(const bk_msgdc *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path) {
    size_t bi, i, dmax = 0, T, d, H, W, F;
    float *mem, *n, *pad, *y, *tot, *n2, *h, *pool, *o;
    int rc = BK_OK;
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    if (!blocks || !x) return BK_ERR_ARG;
    for (bi = 0; bi < n_blocks; ++bi) {
        const bk_msgdc *g = &blocks[bi];
        if (!bk_msgdc_valid(g) || g->d != blocks[0].d || g->H != blocks[0].H || g->W != blocks[0].W ||
            g->fc1.N != blocks[0].fc1.N)
            return BK_ERR_ARG;
        for (i = 0; i < g->n_dil; ++i) dmax = g->dil[i] > dmax ? g->dil[i] : dmax;
    }
    if (B == 0 || n_blocks == 0) return BK_OK;
    d = blocks[0].d, H = blocks[0].H, W = blocks[0].W, F = blocks[0].fc1.N, T = B * H * W;
    mem = (float *)malloc((B * H * (W + 2 * dmax) * d + 6 * T * d + T * F) * sizeof(float));
    if (!mem) return BK_ERR_NOMEM;
    n = mem, y = n + T * d, tot = y + T * d, n2 = tot + T * d, pool = n2 + T * d, o = pool + T * d, h = o + T * d;
    pad = h + T * F;
    for (bi = 0; bi < n_blocks && rc == BK_OK; ++bi) {
        const bk_msgdc *g = &blocks[bi];
        float *tap = taps ? taps + bk_msgdc_tap_floats(blocks, bi, B) : NULL;
        size_t k, b, r, j;
        /* n = norm1(x); its sign decisions sign(n - thr) are the convs' (packed with the offset thr) */
        bk_affine_rows(x, T, d, g->n1_s, g->n1_t, n);
        for (k = 0; k < g->n_dil && rc == BK_OK; ++k) {
            const size_t dl = g->dil[k], Wp = W + 2 * dl;
            bk_conv_desc cd;
            /* circular azimuth padding by dl: padded column j <-> column (j - dl) mod W */
            for (b = 0; b < B; ++b)
                for (r = 0; r < H; ++r)
                    for (j = 0; j < Wp; ++j)
                        memcpy(pad + ((b * H + r) * Wp + j) * d, n + ((b * H + r) * W + (j + W - dl) % W) * d,
                               d * sizeof(float));
            memset(&cd, 0, sizeof(cd));
            cd.x = pad, cd.N = B, cd.C = d, cd.H = H, cd.W = Wp;
            cd.sn = (ptrdiff_t)(H * Wp * d), cd.sc = 1, cd.sh = (ptrdiff_t)(Wp * d), cd.sw = (ptrdiff_t)d;
            cd.offset = g->thr, cd.groups = g->groups, cd.kh = 3, cd.kw = 3, cd.stride_h = 1, cd.stride_w = 1;
            cd.pad_h = dl, cd.pad_w = 0, cd.dil_h = dl, cd.dil_w = dl; /* zero elevation padding: taps count 0 */
            cd.w = g->conv_w[k], cd.Cout = d, cd.out_kind = BK_OUT_F32, cd.scale = g->conv_scale[k];
            cd.bias = g->conv_bias[k], cd.out = y;
            {
                const double t0 = bk_prof_start();
                rc = bk_conv2d(&cd, p, 1);
                bk_prof_stop(BK_PROF_CONV, t0);
            }
            if (rc != BK_OK) break;
            /* total = RPReLU_1(y_1); total = total + RPReLU_k(y_k) */
            for (i = 0; i < T; ++i)
                for (j = 0; j < d; ++j) {
                    const float u = y[i * d + j] - g->gamma[k][j];
                    const float a = bk_select_nonneg(u, g->slope[k][j] * u) + g->zeta[k][j];
                    tot[i * d + j] = k == 0 ? a : tot[i * d + j] + a;
                }
        }
        if (rc != BK_OK) break;
        for (i = 0; i < T; ++i) /* x = x + norm(total) */
            for (j = 0; j < d; ++j) {
                float v = tot[i * d + j] * g->mn_s[j];
                v = v + g->mn_t[j];
                x[i * d + j] = x[i * d + j] + v;
            }
        /* n2 = norm2(x); x = (x + MLP(n2)) + shifts(n2) */
        bk_affine_rows(x, T, d, g->n2_s, g->n2_t, n2);
        if ((rc = bk_mlp_core(&g->fc1, &g->fc2, g->ls_mlp_s, g->ls_mlp_m, n2, T, h, pool, o, p)) != BK_OK) break;
        if (tap) {
            memcpy(tap, n, T * d * sizeof(float));
            memcpy(tap + T * d, n2, T * d * sizeof(float));
            memcpy(tap + 2 * T * d, h, T * F * sizeof(float));
        }
        rc = bk_add_shifts(x, o, n2, B, H, W, d, g->shift_taps, g->shift_w, g->shift_b);
    }
    free(mem);
    return rc;
}

#ifndef BK_TRUNK_CLONE
int bk_msgdc_from_table(const int64_t *table, size_t n_table, const float *f, size_t nf, const uint64_t *w,
                        size_t nw, bk_msgdc *out, size_t max_blocks, size_t *n_blocks) {
    size_t bi, i;
    if (!table || n_table < 2 || !out || !n_blocks) return BK_ERR_ARG;
    if (table[0] < 0 || (uint64_t)table[0] > max_blocks || table[1] != BK_GC_FIELDS) return BK_ERR_ARG;
    if (n_table < 2 + (size_t)table[0] * BK_GC_FIELDS) return BK_ERR_ARG;
    *n_blocks = 0;
    for (bi = 0; bi < (size_t)table[0]; ++bi) {
        const int64_t *t = table + 2 + bi * BK_GC_FIELDS;
        bk_msgdc *g = &out[bi];
        bk_block_linear *lin[2];
        size_t d, F;
        int ok = 1;
        memset(g, 0, sizeof(*g));
        if (t[BK_GC_D] <= 0 || t[BK_GC_FFN] <= 0 || t[BK_GC_H] <= 0 || t[BK_GC_W] <= 0 || t[BK_GC_GROUPS] <= 0 ||
            t[BK_GC_NDIL] < 1 || t[BK_GC_NDIL] > BK_GC_MAX_DIL || t[BK_GC_SHIFT_TAPS] < 0)
            return BK_ERR_ARG;
        d = (size_t)t[BK_GC_D], F = (size_t)t[BK_GC_FFN];
        g->d = d, g->H = (size_t)t[BK_GC_H], g->W = (size_t)t[BK_GC_W], g->groups = (size_t)t[BK_GC_GROUPS];
        g->n_dil = (size_t)t[BK_GC_NDIL], g->shift_taps = (size_t)t[BK_GC_SHIFT_TAPS];
        if (d % g->groups || F % d) return BK_ERR_ARG;
        ok &= bk_tl_floats(t[BK_GC_N1S], d, f, nf, 0, &g->n1_s) & bk_tl_floats(t[BK_GC_N1T], d, f, nf, 0, &g->n1_t);
        ok &= bk_tl_floats(t[BK_GC_THR], d, f, nf, 0, &g->thr);
        ok &= bk_tl_floats(t[BK_GC_MNS], d, f, nf, 0, &g->mn_s) & bk_tl_floats(t[BK_GC_MNT], d, f, nf, 0, &g->mn_t);
        ok &= bk_tl_floats(t[BK_GC_N2S], d, f, nf, 0, &g->n2_s) & bk_tl_floats(t[BK_GC_N2T], d, f, nf, 0, &g->n2_t);
        ok &= bk_tl_floats(t[BK_GC_LSMS], d, f, nf, 1, &g->ls_mlp_s);
        ok &= bk_tl_floats(t[BK_GC_LSMM], d, f, nf, 1, &g->ls_mlp_m);
        if (g->shift_taps) {
            ok &= bk_tl_floats(t[BK_GC_SHIFT_W], d * g->shift_taps, f, nf, 0, &g->shift_w);
            ok &= bk_tl_floats(t[BK_GC_SHIFT_B], d, f, nf, 0, &g->shift_b);
        }
        lin[0] = &g->fc1, lin[1] = &g->fc2;
        for (i = 0; i < 2 && ok; ++i)
            ok &= bk_linear_parse(t + BK_GC_FC1 + i * BK_LIN_FIELDS, i ? F : d, i ? d : F, f, nf, w, nw, lin[i]);
        for (i = 0; i < g->n_dil && ok; ++i) {
            const int64_t *e = t + BK_GC_CONV + i * BK_CV_FIELDS;
            const size_t nwords = bk_conv_weight_words(d, d / g->groups, 3, 3, g->groups);
            if (e[BK_CV_DIL] < 1 || e[BK_CV_W] < 0 || (uint64_t)e[BK_CV_W] > nw || nwords > nw - (size_t)e[BK_CV_W])
                return BK_ERR_ARG;
            g->dil[i] = (size_t)e[BK_CV_DIL], g->conv_w[i] = w + e[BK_CV_W];
            ok &= bk_tl_floats(e[BK_CV_SCALE], d, f, nf, 0, &g->conv_scale[i]);
            ok &= bk_tl_floats(e[BK_CV_BIAS], d, f, nf, 1, &g->conv_bias[i]);
            ok &= bk_tl_floats(e[BK_CV_GAMMA], d, f, nf, 0, &g->gamma[i]);
            ok &= bk_tl_floats(e[BK_CV_SLOPE], d, f, nf, 0, &g->slope[i]);
            ok &= bk_tl_floats(e[BK_CV_ZETA], d, f, nf, 0, &g->zeta[i]);
        }
        if (!ok || !bk_msgdc_valid(g)) return BK_ERR_ARG;
        *n_blocks = bi + 1;
    }
    return BK_OK;
}

/* ------------------------------------------------------------------ entry points: the build of the resolved path */
void bk_layernorm_row(const float *x, size_t C, const float *g, const float *b, float eps, float *y) {
    bk_ln_row(x, C, g, b, eps, y);
}

/* BK_TRUNK_DISPATCH(fn, slot, args): fn's build for the resolved path p, timed in the profile slot */
#ifdef BK_X86
#define BK_TRUNK_DISPATCH(fn, slot, args)                                                                             \
    do {                                                                                                              \
        const double t0 = bk_prof_start();                                                                            \
        const int rc =                                                                                                \
            p == BK_PATH_AVX512 ? fn##_avx512 args : (p == BK_PATH_AVX2 ? fn##_avx2 args : fn##_portable args);     \
        bk_prof_stop(slot, t0);                                                                                       \
        return rc;                                                                                                    \
    } while (0)
#else
#define BK_TRUNK_DISPATCH(fn, slot, args)                                                                             \
    do {                                                                                                              \
        const double t0 = bk_prof_start();                                                                            \
        const int rc = fn##_portable args;                                                                            \
        bk_prof_stop(slot, t0);                                                                                       \
        return rc;                                                                                                    \
    } while (0)
#endif

int bk_transformer_f32(const bk_tlayer *layers, size_t n_layers, float *x, size_t B, size_t L, float *taps, int path) {
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    BK_TRUNK_DISPATCH(bk_transformer_f32, BK_PROF_TRUNK, (layers, n_layers, x, B, L, taps, p));
}

int bk_msmha_f32(const bk_msmha *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path) {
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    BK_TRUNK_DISPATCH(bk_msmha_f32, BK_PROF_BLOCKS, (blocks, n_blocks, x, B, taps, p));
}

int bk_msgdc_f32(const bk_msgdc *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path) {
    const int p = bk_resolve_path(path);
    if (p < 0) return p;
    BK_TRUNK_DISPATCH(bk_msgdc_f32, BK_PROF_BLOCKS, (blocks, n_blocks, x, B, taps, p));
}
#endif /* !BK_TRUNK_CLONE */
