/* bk_scalar.c - the portable scalar path (any C99 compiler; BK_POP64 is __builtin_popcountll where GCC / Clang
 * provide it). */
#include "bk_internal.h"

#include <string.h>

void bk_micro_scalar(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel,
                     size_t kw, int32_t *P) {
    uint32_t acc[BK_MR][BK_NR];
    int p, r, c;
    size_t k;
    memset(acc, 0, sizeof(acc));
    for (p = 0; p < planes; ++p) {
        const uint64_t *a0 = arows[0] + (size_t)p * pstride, *a1 = arows[1] + (size_t)p * pstride;
        const uint64_t *a2 = arows[2] + (size_t)p * pstride, *a3 = arows[3] + (size_t)p * pstride;
        for (k = 0; k < kw; ++k) {
            const uint64_t *w = panel + k * BK_NR;
            const uint64_t x0 = a0[k], x1 = a1[k], x2 = a2[k], x3 = a3[k];
            if (op == BK_OP_XOR) {
                for (c = 0; c < BK_NR; ++c) {
                    acc[0][c] += BK_POP64(x0 ^ w[c]);
                    acc[1][c] += BK_POP64(x1 ^ w[c]);
                    acc[2][c] += BK_POP64(x2 ^ w[c]);
                    acc[3][c] += BK_POP64(x3 ^ w[c]);
                }
            } else {
                for (c = 0; c < BK_NR; ++c) {
                    acc[0][c] += BK_POP64(x0 & w[c]);
                    acc[1][c] += BK_POP64(x1 & w[c]);
                    acc[2][c] += BK_POP64(x2 & w[c]);
                    acc[3][c] += BK_POP64(x3 & w[c]);
                }
            }
        }
    }
    for (r = 0; r < BK_MR; ++r)
        for (c = 0; c < BK_NR; ++c) P[r * BK_NR + c] = (int32_t)acc[r][c];
}

void bk_epi_scalar(const bk_gemm_desc *d, const int32_t *P, size_t i0, int mr, size_t j0, int nr,
                   const int32_t *base) {
    int r, c;
    for (r = 0; r < mr; ++r) {
        const size_t i = i0 + (size_t)r;
        const int32_t *corr = d->corr ? d->corr + i * d->ldcorr + j0 : NULL;
        int32_t acc[BK_NR];
        for (c = 0; c < nr; ++c) acc[c] = base[r] - 2 * P[r * BK_NR + c] - (corr ? corr[c] : 0);
        if (d->out_kind == BK_OUT_INT32) {
            int32_t *o = (int32_t *)d->out + i * d->ldo + j0;
            for (c = 0; c < nr; ++c) o[c] = acc[c];
        } else if (d->out_kind == BK_OUT_F32) {
            float *o = (float *)d->out + i * d->ldo + j0;
            for (c = 0; c < nr; ++c) {
                float v = (float)acc[c];
                if (d->scale) v = v * d->scale[j0 + (size_t)c];
                if (d->bias) v = v + d->bias[j0 + (size_t)c];
                o[c] = v;
            }
        } else {
            unsigned byte = 0;
            for (c = 0; c < nr; ++c) {
                unsigned bit = acc[c] < d->thr[j0 + (size_t)c] ? 1u : 0u;
                if (d->flip) bit ^= (unsigned)(d->flip[j0 + (size_t)c] & 1u);
                byte |= bit << c;
            }
            ((uint8_t *)d->out)[i * d->ldo + j0 / 8] = (uint8_t)byte;
        }
    }
}

void bk_pack_scalar(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, uint64_t *out,
                    size_t ldo) {
    size_t i, k, wd;
    const size_t kw = bk_words(K);
    for (i = 0; i < M; ++i) {
        const float *row = x + (ptrdiff_t)i * sm;
        uint64_t *o = out + i * ldo;
        for (wd = 0; wd < kw; ++wd) {
            uint64_t word = 0;
            const size_t k0 = wd * 64, k1 = k0 + 64 < K ? k0 + 64 : K;
            for (k = k0; k < k1; ++k) {
                const float v = offset ? row[k] - offset[k] : row[k];
                word |= (uint64_t)(v < 0.0f) << (k - k0);
            }
            o[wd] = word;
        }
        for (wd = kw; wd < ldo; ++wd) o[wd] = 0;
    }
}

uint64_t bk_stream_scalar(const uint64_t *a, const uint64_t *b, size_t n, size_t reps) {
    uint64_t s0 = 0, s1 = 0, s2 = 0, s3 = 0;
    size_t r, k;
    for (r = 0; r < reps; ++r) {
#if defined(__GNUC__) || defined(__clang__)
        __asm__ __volatile__("" : "+r"(a), "+r"(b)); /* keep the compiler from folding the repetitions */
#endif
        for (k = 0; k + 4 <= n; k += 4) {
            s0 += BK_POP64(a[k] ^ b[k]);
            s1 += BK_POP64(a[k + 1] ^ b[k + 1]);
            s2 += BK_POP64(a[k + 2] ^ b[k + 2]);
            s3 += BK_POP64(a[k + 3] ^ b[k + 3]);
        }
        for (; k < n; ++k) s0 += BK_POP64(a[k] ^ b[k]);
    }
    return s0 + s1 + s2 + s3;
}
