/* bk_x86.c - AVX2 and AVX-512 paths. Every function carries its own target attribute, so this file compiles with
 * plain x86-64 flags and the binary still runs on CPUs without AVX2/AVX-512 (the dispatcher never calls these there).
 */
#include "bk_internal.h"

#ifdef BK_X86

#include <cpuid.h>
#include <immintrin.h>
#include <string.h>

/* ---------- CPU detection (cpuid + xgetbv: the OS must save the YMM / ZMM state) ---------- */
static uint64_t bk_xgetbv0(void) {
    uint32_t lo, hi;
    __asm__ __volatile__(".byte 0x0f, 0x01, 0xd0" : "=a"(lo), "=d"(hi) : "c"(0)); /* xgetbv */
    return ((uint64_t)hi << 32) | lo;
}

static int bk_os_saves(uint64_t mask) {
    unsigned a, b, c, d;
    if (!__get_cpuid(1, &a, &b, &c, &d)) return 0;
    if (!(c & (1u << 27))) return 0; /* OSXSAVE */
    return (bk_xgetbv0() & mask) == mask;
}

/* cpuid traps to the hypervisor in a VM (microseconds): detect once. The cached values are facts of the CPU, written
 * once with the same value by whichever thread gets there first (an idempotent, benign race). */
static int bk_detect_avx2(void) {
    unsigned a, b, c, d;
    if (!__get_cpuid(1, &a, &b, &c, &d)) return 0;
    if (!(c & (1u << 28))) return 0; /* AVX */
    if (!bk_os_saves(0x6)) return 0; /* XMM | YMM */
    if (__get_cpuid_max(0, NULL) < 7) return 0;
    if (!(c & (1u << 23))) return 0; /* POPCNT (every AVX2 CPU has it; the AVX2 path uses both) */
    __cpuid_count(7, 0, a, b, c, d);
    return (b & (1u << 5)) != 0; /* AVX2 */
}

static int bk_detect_avx512(void) {
    unsigned a, b, c, d;
    if (!bk_detect_avx2()) return 0;
    if (!bk_os_saves(0xE6)) return 0; /* XMM | YMM | opmask | ZMM_Hi256 | Hi16_ZMM */
    __cpuid_count(7, 0, a, b, c, d);
    return (b & (1u << 16)) && (c & (1u << 14)); /* AVX512F and AVX512_VPOPCNTDQ */
}

static volatile int bk_has_avx2_cache = -1, bk_has_avx512_cache = -1;

int bk_cpu_has_avx2(void) {
    if (bk_has_avx2_cache < 0) bk_has_avx2_cache = bk_detect_avx2();
    return bk_has_avx2_cache;
}

int bk_cpu_has_avx512(void) {
    if (bk_has_avx512_cache < 0) bk_has_avx512_cache = bk_detect_avx512();
    return bk_has_avx512_cache;
}

/* ---------- AVX2 ---------- */
#define BK_AVX2 __attribute__((target("avx2,popcnt")))
#define BK_AVX2_INLINE static inline __attribute__((target("avx2,popcnt"), always_inline))

/* per-byte popcount (0..8) by the vpshufb nibble lookup */
BK_AVX2_INLINE __m256i bk_pc8(__m256i v, __m256i lut, __m256i m4) {
    const __m256i lo = _mm256_and_si256(v, m4);
    const __m256i hi = _mm256_and_si256(_mm256_srli_epi16(v, 4), m4);
    return _mm256_add_epi8(_mm256_shuffle_epi8(lut, lo), _mm256_shuffle_epi8(lut, hi));
}

BK_AVX2_INLINE __m256i bk_lut(void) {
    return _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3,
                            3, 4);
}

/* Byte counters hold at most 8 per step: 31 steps (248) before they are folded into 64-bit lanes. */
#define BK_AVX2_CHUNK 31

/* rows[r] = 8 int32 popcount sums of row r (r < nrows; nrows is a compile-time constant at every call site).
 * Rows 0-1 run on the vector unit (vpshufb nibble popcount; each step's byte counts (<= 8) folded into 64-bit lanes
 * by vpsadbw), rows 2-3 at the same time on the integer ALUs with POPCNT, two columns per 64-bit register (32-bit
 * halves; sums <= 64 kw fit). AMD Zen issues the two streams to separate pipes, so they overlap. */
BK_AVX2_INLINE void bk_micro_avx2_rows(const int is_xor, const int nrows, const uint64_t *const *arows, int planes,
                                       size_t pstride, const uint64_t *panel, size_t kw, __m256i *rows) {
    const __m256i lut = bk_lut(), m4 = _mm256_set1_epi8(0x0f), zero = _mm256_setzero_si256();
    __m256i q00 = zero, q01 = zero, q10 = zero, q11 = zero;
    uint64_t s20 = 0, s21 = 0, s22 = 0, s23 = 0, s30 = 0, s31 = 0, s32 = 0, s33 = 0;
    int p;
    for (p = 0; p < planes; ++p) {
        const uint64_t *a0 = arows[0] + (size_t)p * pstride;
        const uint64_t *a1 = arows[nrows > 1 ? 1 : 0] + (size_t)p * pstride;
        const uint64_t *a2 = arows[nrows > 2 ? 2 : 0] + (size_t)p * pstride;
        const uint64_t *a3 = arows[nrows > 3 ? 3 : 0] + (size_t)p * pstride;
        size_t k;
        for (k = 0; k < kw; ++k) {
            const uint64_t *wp = panel + k * BK_NR;
            const __m256i w0 = _mm256_loadu_si256((const __m256i *)wp);
            const __m256i w1 = _mm256_loadu_si256((const __m256i *)(wp + 4));
#define BK_OP64(x, w) (is_xor ? ((x) ^ (w)) : ((x) & (w)))
#define BK_PC(x) ((uint64_t)_mm_popcnt_u64(x))
#define BK_SCALAR_ROW(x, s0, s1, s2, s3)                                                                             \
    do {                                                                                                             \
        s0 += BK_PC(BK_OP64(x, wp[0])) | (BK_PC(BK_OP64(x, wp[1])) << 32);                                           \
        s1 += BK_PC(BK_OP64(x, wp[2])) | (BK_PC(BK_OP64(x, wp[3])) << 32);                                           \
        s2 += BK_PC(BK_OP64(x, wp[4])) | (BK_PC(BK_OP64(x, wp[5])) << 32);                                           \
        s3 += BK_PC(BK_OP64(x, wp[6])) | (BK_PC(BK_OP64(x, wp[7])) << 32);                                           \
    } while (0)
#define BK_VECTOR_ROW(ap, qa, qb)                                                                                    \
    do {                                                                                                             \
        const __m256i x = _mm256_set1_epi64x((long long)(ap)[k]);                                                    \
        const __m256i t0 = is_xor ? _mm256_xor_si256(x, w0) : _mm256_and_si256(x, w0);                              \
        const __m256i t1 = is_xor ? _mm256_xor_si256(x, w1) : _mm256_and_si256(x, w1);                              \
        qa = _mm256_add_epi64(qa, _mm256_sad_epu8(bk_pc8(t0, lut, m4), zero));                                       \
        qb = _mm256_add_epi64(qb, _mm256_sad_epu8(bk_pc8(t1, lut, m4), zero));                                       \
    } while (0)
            BK_VECTOR_ROW(a0, q00, q01);
            if (nrows > 1) BK_VECTOR_ROW(a1, q10, q11);
            if (nrows > 2) {
                const uint64_t x2 = a2[k];
                BK_SCALAR_ROW(x2, s20, s21, s22, s23);
            }
            if (nrows > 3) {
                const uint64_t x3 = a3[k];
                BK_SCALAR_ROW(x3, s30, s31, s32, s33);
            }
#undef BK_VECTOR_ROW
#undef BK_SCALAR_ROW
#undef BK_PC
#undef BK_OP64
        }
    }
    {
        /* 2 x 4 64-bit lanes -> 8 int32 per row; the scalar rows already hold int32 pairs in column order */
        const __m256i idx = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
#define BK_ROW(lo, hi) \
    _mm256_permute2x128_si256(_mm256_permutevar8x32_epi32(lo, idx), _mm256_permutevar8x32_epi32(hi, idx), 0x20)
        rows[0] = BK_ROW(q00, q01);
        rows[1] = nrows > 1 ? BK_ROW(q10, q11) : zero;
        rows[2] = nrows > 2 ? _mm256_setr_epi64x((long long)s20, (long long)s21, (long long)s22, (long long)s23) : zero;
        rows[3] = nrows > 3 ? _mm256_setr_epi64x((long long)s30, (long long)s31, (long long)s32, (long long)s33) : zero;
#undef BK_ROW
    }
}

/* Calls the micro-kernel specialised for op and the number of live rows. */
#define BK_DISPATCH_ROWS(fn, is_xor, mr, arows, planes, pstride, panel, kw, rows)                                   \
    do {                                                                                                            \
        if (is_xor) {                                                                                               \
            switch (mr) {                                                                                           \
            case 1: fn(1, 1, arows, planes, pstride, panel, kw, rows); break;                                       \
            case 2: fn(1, 2, arows, planes, pstride, panel, kw, rows); break;                                       \
            case 3: fn(1, 3, arows, planes, pstride, panel, kw, rows); break;                                       \
            default: fn(1, 4, arows, planes, pstride, panel, kw, rows); break;                                      \
            }                                                                                                       \
        } else {                                                                                                    \
            switch (mr) {                                                                                           \
            case 1: fn(0, 1, arows, planes, pstride, panel, kw, rows); break;                                       \
            case 2: fn(0, 2, arows, planes, pstride, panel, kw, rows); break;                                       \
            case 3: fn(0, 3, arows, planes, pstride, panel, kw, rows); break;                                       \
            default: fn(0, 4, arows, planes, pstride, panel, kw, rows); break;                                      \
            }                                                                                                       \
        }                                                                                                           \
    } while (0)

BK_AVX2 void bk_micro_avx2(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel,
                           size_t kw, int32_t *P) {
    __m256i rows[BK_MR];
    int r;
    BK_DISPATCH_ROWS(bk_micro_avx2_rows, op == BK_OP_XOR, BK_MR, arows, planes, pstride, panel, kw, rows);
    for (r = 0; r < BK_MR; ++r) _mm256_storeu_si256((__m256i *)(P + r * BK_NR), rows[r]);
}

/* Output transform of one full-width tile (8 columns) straight from the popcount registers. */
typedef struct {
    __m256 s, b;
    __m256i t;
    unsigned flipbits;
} bk_epi_consts;

BK_AVX2_INLINE void bk_epi_consts_load(const bk_gemm_desc *d, size_t j0, bk_epi_consts *e) {
    int c;
    e->s = d->scale ? _mm256_loadu_ps(d->scale + j0) : _mm256_set1_ps(1.0f);
    e->b = d->bias ? _mm256_loadu_ps(d->bias + j0) : _mm256_setzero_ps();
    e->t = d->thr ? _mm256_loadu_si256((const __m256i *)(d->thr + j0)) : _mm256_setzero_si256();
    e->flipbits = 0;
    if (d->flip)
        for (c = 0; c < BK_NR; ++c) e->flipbits |= (unsigned)(d->flip[j0 + (size_t)c] & 1u) << c;
}

BK_AVX2_INLINE void bk_epi_avx2_rows(const bk_gemm_desc *d, const bk_epi_consts *e, const __m256i *rows, size_t i0,
                                     int mr, size_t j0, const int32_t *base) {
    int r;
    for (r = 0; r < mr; ++r) {
        const size_t i = i0 + (size_t)r;
        __m256i acc = _mm256_sub_epi32(_mm256_set1_epi32(base[r]), _mm256_slli_epi32(rows[r], 1));
        if (d->corr) acc = _mm256_sub_epi32(acc, _mm256_loadu_si256((const __m256i *)(d->corr + i * d->ldcorr + j0)));
        if (d->out_kind == BK_OUT_F32) {
            __m256 v = _mm256_cvtepi32_ps(acc);
            if (d->scale) v = _mm256_mul_ps(v, e->s);
            if (d->bias) v = _mm256_add_ps(v, e->b);
            _mm256_storeu_ps((float *)d->out + i * d->ldo + j0, v);
        } else if (d->out_kind == BK_OUT_INT32) {
            _mm256_storeu_si256((__m256i *)((int32_t *)d->out + i * d->ldo + j0), acc);
        } else {
            const unsigned m = (unsigned)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpgt_epi32(e->t, acc)));
            ((uint8_t *)d->out)[i * d->ldo + j0 / 8] = (uint8_t)(m ^ e->flipbits);
        }
    }
}

BK_AVX2 void bk_tiles_avx2(const bk_gemm_desc *d, size_t panel, size_t mt0, size_t mt1, const int32_t *rowbase) {
    const size_t j0 = panel * BK_NR;
    const int nr = (int)(d->N - j0 < BK_NR ? d->N - j0 : BK_NR);
    const uint64_t *pw = d->w + panel * d->kw * BK_NR;
    int32_t kbase[BK_MR], P[BK_MR * BK_NR];
    const uint64_t *arows[BK_MR];
    bk_epi_consts e;
    size_t mt;
    int r;
    e.s = e.b = _mm256_setzero_ps();
    e.t = _mm256_setzero_si256();
    e.flipbits = 0;
    for (r = 0; r < BK_MR; ++r) kbase[r] = (int32_t)d->K;
    if (nr == BK_NR) bk_epi_consts_load(d, j0, &e);
    for (mt = mt0; mt < mt1; ++mt) {
        const size_t i0 = mt * BK_MR;
        const int mr = (int)(d->M - i0 < BK_MR ? d->M - i0 : BK_MR);
        const int32_t *base = rowbase ? rowbase + i0 : kbase;
        __m256i rows[BK_MR];
        for (r = 0; r < BK_MR; ++r) arows[r] = d->a + (i0 + (size_t)(r < mr ? r : mr - 1)) * d->lda;
        BK_DISPATCH_ROWS(bk_micro_avx2_rows, d->op == BK_OP_XOR, mr, arows, d->planes, d->plane_stride, pw, d->kw, rows);
        if (nr == BK_NR) {
            bk_epi_avx2_rows(d, &e, rows, i0, mr, j0, base);
        } else {
            for (r = 0; r < BK_MR; ++r) _mm256_storeu_si256((__m256i *)(P + r * BK_NR), rows[r]);
            bk_epi_scalar(d, P, i0, mr, j0, nr, base);
        }
    }
}

BK_AVX2 void bk_epi_avx2(const bk_gemm_desc *d, const int32_t *P, size_t i0, int mr, size_t j0, int nr,
                         const int32_t *base) {
    int r;
    if (nr != BK_NR) {
        bk_epi_scalar(d, P, i0, mr, j0, nr, base);
        return;
    }
    if (d->out_kind == BK_OUT_F32) {
        const __m256 s = d->scale ? _mm256_loadu_ps(d->scale + j0) : _mm256_set1_ps(1.0f);
        const __m256 b = d->bias ? _mm256_loadu_ps(d->bias + j0) : _mm256_setzero_ps();
        for (r = 0; r < mr; ++r) {
            const size_t i = i0 + (size_t)r;
            __m256i acc = _mm256_sub_epi32(_mm256_set1_epi32(base[r]),
                                           _mm256_slli_epi32(_mm256_loadu_si256((const __m256i *)(P + r * BK_NR)), 1));
            __m256 v;
            if (d->corr) acc = _mm256_sub_epi32(acc, _mm256_loadu_si256((const __m256i *)(d->corr + i * d->ldcorr + j0)));
            v = _mm256_cvtepi32_ps(acc);
            if (d->scale) v = _mm256_mul_ps(v, s);
            if (d->bias) v = _mm256_add_ps(v, b);
            _mm256_storeu_ps((float *)d->out + i * d->ldo + j0, v);
        }
    } else if (d->out_kind == BK_OUT_INT32) {
        for (r = 0; r < mr; ++r) {
            const size_t i = i0 + (size_t)r;
            __m256i acc = _mm256_sub_epi32(_mm256_set1_epi32(base[r]),
                                           _mm256_slli_epi32(_mm256_loadu_si256((const __m256i *)(P + r * BK_NR)), 1));
            if (d->corr) acc = _mm256_sub_epi32(acc, _mm256_loadu_si256((const __m256i *)(d->corr + i * d->ldcorr + j0)));
            _mm256_storeu_si256((__m256i *)((int32_t *)d->out + i * d->ldo + j0), acc);
        }
    } else {
        const __m256i t = _mm256_loadu_si256((const __m256i *)(d->thr + j0));
        unsigned flipbits = 0;
        int c;
        if (d->flip)
            for (c = 0; c < BK_NR; ++c) flipbits |= (unsigned)(d->flip[j0 + (size_t)c] & 1u) << c;
        for (r = 0; r < mr; ++r) {
            const size_t i = i0 + (size_t)r;
            __m256i acc = _mm256_sub_epi32(_mm256_set1_epi32(base[r]),
                                           _mm256_slli_epi32(_mm256_loadu_si256((const __m256i *)(P + r * BK_NR)), 1));
            if (d->corr) acc = _mm256_sub_epi32(acc, _mm256_loadu_si256((const __m256i *)(d->corr + i * d->ldcorr + j0)));
            {
                const unsigned m = (unsigned)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpgt_epi32(t, acc)));
                ((uint8_t *)d->out)[i * d->ldo + j0 / 8] = (uint8_t)(m ^ flipbits);
            }
        }
    }
}

BK_AVX2 void bk_pack_avx2(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, uint64_t *out,
                          size_t ldo) {
    const size_t kw = bk_words(K);
    const __m256 zero = _mm256_setzero_ps();
    size_t i;
    for (i = 0; i < M; ++i) {
        const float *row = x + (ptrdiff_t)i * sm;
        uint64_t *o = out + i * ldo;
        size_t wd, k;
        for (wd = 0; wd + 1 <= K / 64; ++wd) {
            uint64_t word = 0;
            int g;
            for (g = 0; g < 8; ++g) {
                const size_t k0 = wd * 64 + (size_t)g * 8;
                __m256 v = _mm256_loadu_ps(row + k0);
                if (offset) v = _mm256_sub_ps(v, _mm256_loadu_ps(offset + k0));
                word |= (uint64_t)(unsigned)_mm256_movemask_ps(_mm256_cmp_ps(v, zero, _CMP_LT_OQ)) << (g * 8);
            }
            o[wd] = word;
        }
        if (wd < kw) { /* tail word */
            uint64_t word = 0;
            for (k = wd * 64; k < K; ++k) {
                const float v = offset ? row[k] - offset[k] : row[k];
                word |= (uint64_t)(v < 0.0f) << (k - wd * 64);
            }
            o[wd++] = word;
        }
        for (; wd < ldo; ++wd) o[wd] = 0;
    }
}

/* vector-only stream: vpshufb nibble popcount of a XOR b, byte counts folded by vpsadbw every 31 steps */
BK_AVX2 uint64_t bk_stream_avx2_vec(const uint64_t *a, const uint64_t *b, size_t n, size_t reps) {
    const __m256i lut = bk_lut(), m4 = _mm256_set1_epi8(0x0f), zero = _mm256_setzero_si256();
    __m256i q = zero;
    uint64_t lanes[4], tail = 0;
    size_t r;
    const size_t nv = n / 16; /* 4 vectors (16 words) per step */
    for (r = 0; r < reps; ++r) {
        size_t s0, k;
        __asm__ __volatile__("" : "+r"(a), "+r"(b));
        for (s0 = 0; s0 < nv; s0 += BK_AVX2_CHUNK) {
            const size_t s1 = s0 + BK_AVX2_CHUNK < nv ? s0 + BK_AVX2_CHUNK : nv;
            __m256i c0 = zero, c1 = zero, c2 = zero, c3 = zero;
            size_t st;
            for (st = s0; st < s1; ++st) {
                const __m256i *pa = (const __m256i *)(a + st * 16), *pb = (const __m256i *)(b + st * 16);
                c0 = _mm256_add_epi8(c0, bk_pc8(_mm256_xor_si256(_mm256_loadu_si256(pa), _mm256_loadu_si256(pb)), lut, m4));
                c1 = _mm256_add_epi8(c1, bk_pc8(_mm256_xor_si256(_mm256_loadu_si256(pa + 1), _mm256_loadu_si256(pb + 1)), lut, m4));
                c2 = _mm256_add_epi8(c2, bk_pc8(_mm256_xor_si256(_mm256_loadu_si256(pa + 2), _mm256_loadu_si256(pb + 2)), lut, m4));
                c3 = _mm256_add_epi8(c3, bk_pc8(_mm256_xor_si256(_mm256_loadu_si256(pa + 3), _mm256_loadu_si256(pb + 3)), lut, m4));
            }
            q = _mm256_add_epi64(q, _mm256_add_epi64(_mm256_add_epi64(_mm256_sad_epu8(c0, zero), _mm256_sad_epu8(c1, zero)),
                                                     _mm256_add_epi64(_mm256_sad_epu8(c2, zero), _mm256_sad_epu8(c3, zero))));
        }
        for (k = nv * 16; k < n; ++k) tail += (uint64_t)_mm_popcnt_u64(a[k] ^ b[k]);
    }
    _mm256_storeu_si256((__m256i *)lanes, q);
    return lanes[0] + lanes[1] + lanes[2] + lanes[3] + tail;
}

/* integer-only stream: POPCNT of a XOR b, four independent sums */
__attribute__((target("popcnt"))) uint64_t bk_stream_popcnt(const uint64_t *a, const uint64_t *b, size_t n,
                                                             size_t reps) {
    uint64_t s0 = 0, s1 = 0, s2 = 0, s3 = 0;
    size_t r, k;
    for (r = 0; r < reps; ++r) {
        __asm__ __volatile__("" : "+r"(a), "+r"(b));
        for (k = 0; k + 4 <= n; k += 4) {
            s0 += (uint64_t)_mm_popcnt_u64(a[k] ^ b[k]);
            s1 += (uint64_t)_mm_popcnt_u64(a[k + 1] ^ b[k + 1]);
            s2 += (uint64_t)_mm_popcnt_u64(a[k + 2] ^ b[k + 2]);
            s3 += (uint64_t)_mm_popcnt_u64(a[k + 3] ^ b[k + 3]);
        }
        for (; k < n; ++k) s0 += (uint64_t)_mm_popcnt_u64(a[k] ^ b[k]);
    }
    return s0 + s1 + s2 + s3;
}

/* The AVX2 path's stream, as its GEMM micro-kernel runs: of every 16 words, 8 go through the vector unit (vpshufb +
 * vpsadbw) and 8 through POPCNT on the integer ALUs at the same time. */
BK_AVX2 uint64_t bk_stream_avx2(const uint64_t *a, const uint64_t *b, size_t n, size_t reps) {
    const __m256i lut = bk_lut(), m4 = _mm256_set1_epi8(0x0f), zero = _mm256_setzero_si256();
    __m256i q0 = zero, q1 = zero;
    uint64_t lanes[4], s0 = 0, s1 = 0, s2 = 0, s3 = 0, tail = 0;
    size_t r;
    const size_t ns = n / 16;
    for (r = 0; r < reps; ++r) {
        size_t st, k;
        __asm__ __volatile__("" : "+r"(a), "+r"(b));
        for (st = 0; st < ns; ++st) {
            const uint64_t *pa = a + st * 16, *pb = b + st * 16;
            q0 = _mm256_add_epi64(q0, _mm256_sad_epu8(bk_pc8(_mm256_xor_si256(_mm256_loadu_si256((const __m256i *)pa),
                                                                              _mm256_loadu_si256((const __m256i *)pb)),
                                                             lut, m4),
                                                      zero));
            q1 = _mm256_add_epi64(q1, _mm256_sad_epu8(bk_pc8(_mm256_xor_si256(_mm256_loadu_si256((const __m256i *)(pa + 4)),
                                                                              _mm256_loadu_si256((const __m256i *)(pb + 4))),
                                                             lut, m4),
                                                      zero));
            s0 += (uint64_t)_mm_popcnt_u64(pa[8] ^ pb[8]) + (uint64_t)_mm_popcnt_u64(pa[12] ^ pb[12]);
            s1 += (uint64_t)_mm_popcnt_u64(pa[9] ^ pb[9]) + (uint64_t)_mm_popcnt_u64(pa[13] ^ pb[13]);
            s2 += (uint64_t)_mm_popcnt_u64(pa[10] ^ pb[10]) + (uint64_t)_mm_popcnt_u64(pa[14] ^ pb[14]);
            s3 += (uint64_t)_mm_popcnt_u64(pa[11] ^ pb[11]) + (uint64_t)_mm_popcnt_u64(pa[15] ^ pb[15]);
        }
        for (k = ns * 16; k < n; ++k) tail += (uint64_t)_mm_popcnt_u64(a[k] ^ b[k]);
    }
    _mm256_storeu_si256((__m256i *)lanes, _mm256_add_epi64(q0, q1));
    return lanes[0] + lanes[1] + lanes[2] + lanes[3] + s0 + s1 + s2 + s3 + tail;
}

/* ---------- AVX-512 (VPOPCNTQ) ---------- */
#define BK_AVX512 __attribute__((target("avx2,popcnt,avx512f,avx512vpopcntdq")))
#define BK_AVX512_INLINE static inline __attribute__((target("avx2,popcnt,avx512f,avx512vpopcntdq"), always_inline))

BK_AVX512_INLINE void bk_micro_avx512_rows(const int is_xor, const int nrows, const uint64_t *const *arows, int planes,
                                           size_t pstride, const uint64_t *panel, size_t kw, __m256i *rows) {
    __m512i acc[BK_MR];
    int p, r;
    for (r = 0; r < nrows; ++r) acc[r] = _mm512_setzero_si512();
    for (p = 0; p < planes; ++p) {
        const uint64_t *a[BK_MR];
        size_t k;
        for (r = 0; r < nrows; ++r) a[r] = arows[r] + (size_t)p * pstride;
        for (k = 0; k < kw; ++k) {
            const __m512i w = _mm512_loadu_si512((const void *)(panel + k * BK_NR));
            for (r = 0; r < nrows; ++r) {
                const __m512i x = _mm512_set1_epi64((long long)a[r][k]);
                const __m512i t = is_xor ? _mm512_xor_si512(x, w) : _mm512_and_si512(x, w);
                acc[r] = _mm512_add_epi64(acc[r], _mm512_popcnt_epi64(t));
            }
        }
    }
    for (r = 0; r < nrows; ++r) rows[r] = _mm512_cvtepi64_epi32(acc[r]);
    for (; r < BK_MR; ++r) rows[r] = _mm256_setzero_si256();
}

BK_AVX512 void bk_micro_avx512(int op, const uint64_t *const *arows, int planes, size_t pstride,
                               const uint64_t *panel, size_t kw, int32_t *P) {
    __m256i rows[BK_MR];
    int r;
    BK_DISPATCH_ROWS(bk_micro_avx512_rows, op == BK_OP_XOR, BK_MR, arows, planes, pstride, panel, kw, rows);
    for (r = 0; r < BK_MR; ++r) _mm256_storeu_si256((__m256i *)(P + r * BK_NR), rows[r]);
}

BK_AVX512 void bk_tiles_avx512(const bk_gemm_desc *d, size_t panel, size_t mt0, size_t mt1, const int32_t *rowbase) {
    const size_t j0 = panel * BK_NR;
    const int nr = (int)(d->N - j0 < BK_NR ? d->N - j0 : BK_NR);
    const uint64_t *pw = d->w + panel * d->kw * BK_NR;
    int32_t kbase[BK_MR], P[BK_MR * BK_NR];
    const uint64_t *arows[BK_MR];
    bk_epi_consts e;
    size_t mt;
    int r;
    e.s = e.b = _mm256_setzero_ps();
    e.t = _mm256_setzero_si256();
    e.flipbits = 0;
    for (r = 0; r < BK_MR; ++r) kbase[r] = (int32_t)d->K;
    if (nr == BK_NR) bk_epi_consts_load(d, j0, &e);
    for (mt = mt0; mt < mt1; ++mt) {
        const size_t i0 = mt * BK_MR;
        const int mr = (int)(d->M - i0 < BK_MR ? d->M - i0 : BK_MR);
        const int32_t *base = rowbase ? rowbase + i0 : kbase;
        __m256i rows[BK_MR];
        for (r = 0; r < BK_MR; ++r) arows[r] = d->a + (i0 + (size_t)(r < mr ? r : mr - 1)) * d->lda;
        BK_DISPATCH_ROWS(bk_micro_avx512_rows, d->op == BK_OP_XOR, mr, arows, d->planes, d->plane_stride, pw, d->kw,
                         rows);
        if (nr == BK_NR) {
            bk_epi_avx2_rows(d, &e, rows, i0, mr, j0, base);
        } else {
            for (r = 0; r < BK_MR; ++r) _mm256_storeu_si256((__m256i *)(P + r * BK_NR), rows[r]);
            bk_epi_scalar(d, P, i0, mr, j0, nr, base);
        }
    }
}

BK_AVX512 uint64_t bk_stream_avx512(const uint64_t *a, const uint64_t *b, size_t n, size_t reps) {
    __m512i s0 = _mm512_setzero_si512(), s1 = s0, s2 = s0, s3 = s0;
    uint64_t tail = 0;
    size_t r;
    const size_t nv = n / 32;
    for (r = 0; r < reps; ++r) {
        size_t s, k;
        __asm__ __volatile__("" : "+r"(a), "+r"(b));
        for (s = 0; s < nv; ++s) {
            const uint64_t *pa = a + s * 32, *pb = b + s * 32;
            s0 = _mm512_add_epi64(s0, _mm512_popcnt_epi64(_mm512_xor_si512(_mm512_loadu_si512((const void *)pa),
                                                                            _mm512_loadu_si512((const void *)pb))));
            s1 = _mm512_add_epi64(s1, _mm512_popcnt_epi64(_mm512_xor_si512(
                                          _mm512_loadu_si512((const void *)(pa + 8)), _mm512_loadu_si512((const void *)(pb + 8)))));
            s2 = _mm512_add_epi64(s2, _mm512_popcnt_epi64(_mm512_xor_si512(
                                          _mm512_loadu_si512((const void *)(pa + 16)), _mm512_loadu_si512((const void *)(pb + 16)))));
            s3 = _mm512_add_epi64(s3, _mm512_popcnt_epi64(_mm512_xor_si512(
                                          _mm512_loadu_si512((const void *)(pa + 24)), _mm512_loadu_si512((const void *)(pb + 24)))));
        }
        for (k = nv * 32; k < n; ++k) tail += (uint64_t)__builtin_popcountll(a[k] ^ b[k]);
    }
    return (uint64_t)_mm512_reduce_add_epi64(_mm512_add_epi64(_mm512_add_epi64(s0, s1), _mm512_add_epi64(s2, s3))) +
           tail;
}

#else
typedef int bk_x86_unused; /* ISO C forbids an empty translation unit */
#endif /* BK_X86 */
