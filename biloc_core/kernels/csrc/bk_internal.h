/* bk_internal.h - what the dispatch paths share: micro-kernel and epilogue signatures. Not a public header. */
#ifndef BILOC_BK_INTERNAL_H
#define BILOC_BK_INTERNAL_H

#include "bitkernels.h"

#if defined(__x86_64__) || defined(_M_X64)
#define BK_X86 1
#endif
#if defined(__aarch64__)
#define BK_ARM64 1
#endif

/* popcount of one 64-bit word (the builtin where GCC / Clang provide it, else SWAR) */
#if defined(__GNUC__) || defined(__clang__)
#define BK_POP64(x) ((uint32_t)__builtin_popcountll(x))
#else
static inline uint32_t bk_pop64_swar(uint64_t x) {
    x = x - ((x >> 1) & 0x5555555555555555ULL);
    x = (x & 0x3333333333333333ULL) + ((x >> 2) & 0x3333333333333333ULL);
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0FULL;
    return (uint32_t)((x * 0x0101010101010101ULL) >> 56);
}
#define BK_POP64(x) bk_pop64_swar(x)
#endif

/* P[r * 8 + c] = sum over planes p and words k of popcount(op(arows[r][p * pstride + k], panel[k * 8 + c])),
 * r < BK_MR, c < BK_NR. arows always holds BK_MR valid pointers (missing rows repeat a valid one). */
typedef void (*bk_micro_fn)(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel,
                            size_t kw, int32_t *P);

/* Applies the output transform to a tile: rows i0 .. i0 + mr - 1, columns j0 .. j0 + nr - 1 (nr <= 8), from P. */
typedef void (*bk_epi_fn)(const bk_gemm_desc *d, const int32_t *P, size_t i0, int mr, size_t j0, int nr,
                          const int32_t *base);

/* Packs contiguous float rows (sk == 1): out[i * ldo ...]; bit = (x - offset) < 0. */
typedef void (*bk_pack_fn)(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, uint64_t *out,
                           size_t ldo);

typedef uint64_t (*bk_stream_fn)(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);

/* Runs row tiles mt0 .. mt1 - 1 of column panel `panel` (micro-kernel + output transform). */
typedef void (*bk_tiles_fn)(const bk_gemm_desc *d, size_t panel, size_t mt0, size_t mt1, const int32_t *rowbase);

typedef struct {
    bk_micro_fn micro;
    bk_epi_fn epi;
    bk_tiles_fn tiles; /* NULL: the generic loop over micro + epi */
    bk_pack_fn pack;
    bk_stream_fn stream;
} bk_ops;

void bk_micro_scalar(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel,
                     size_t kw, int32_t *P);
void bk_epi_scalar(const bk_gemm_desc *d, const int32_t *P, size_t i0, int mr, size_t j0, int nr,
                   const int32_t *base);
void bk_pack_scalar(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, uint64_t *out, size_t ldo);
uint64_t bk_stream_scalar(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);

#ifdef BK_X86
void bk_micro_avx2(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel, size_t kw,
                   int32_t *P);
void bk_epi_avx2(const bk_gemm_desc *d, const int32_t *P, size_t i0, int mr, size_t j0, int nr, const int32_t *base);
void bk_tiles_avx2(const bk_gemm_desc *d, size_t panel, size_t mt0, size_t mt1, const int32_t *rowbase);
void bk_tiles_avx512(const bk_gemm_desc *d, size_t panel, size_t mt0, size_t mt1, const int32_t *rowbase);
void bk_pack_avx2(const float *x, size_t M, size_t K, ptrdiff_t sm, const float *offset, uint64_t *out, size_t ldo);
uint64_t bk_stream_avx2(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);
uint64_t bk_stream_avx2_vec(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);
uint64_t bk_stream_popcnt(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);
void bk_micro_avx512(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel,
                     size_t kw, int32_t *P);
uint64_t bk_stream_avx512(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);
int bk_cpu_has_avx2(void);
int bk_cpu_has_avx512(void);
#endif

#ifdef BK_ARM64
void bk_micro_neon(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel, size_t kw,
                   int32_t *P);
uint64_t bk_stream_neon(const uint64_t *a, const uint64_t *b, size_t n, size_t reps);
#endif

/* bk_trunk.c's compute functions per build (the portable one, and on x86 the AVX2 / AVX-512 compiled copies of
 * bk_trunk_avx2.c / bk_trunk_avx512.c); the public entry points call the build of the resolved path. */
#define BK_TRUNK_DECLARE(sfx)                                                                                         \
    int bk_transformer_f32##sfx(const bk_tlayer *layers, size_t n_layers, float *x, size_t B, size_t L, float *taps, \
                                int path);                                                                           \
    int bk_msmha_f32##sfx(const bk_msmha *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path);       \
    int bk_msgdc_f32##sfx(const bk_msgdc *blocks, size_t n_blocks, float *x, size_t B, float *taps, int path);
BK_TRUNK_DECLARE(_portable)
#ifdef BK_X86
BK_TRUNK_DECLARE(_avx2)
BK_TRUNK_DECLARE(_avx512)
#endif

/* Profile (bk_core.c): t0 = bk_prof_start() is 0 when profiling is off; bk_prof_stop(slot, t0) adds the seconds
 * since t0 to the slot (nothing when t0 is 0). */
double bk_prof_start(void);
void bk_prof_stop(int slot, double t0);

/* Token LayerNorm of one row (bk_trunk.c): moments in double, then y = (x * rstd + (-rstd * mean)) * g + b. */
void bk_layernorm_row(const float *x, size_t C, const float *g, const float *b, float eps, float *y);

#endif /* BILOC_BK_INTERNAL_H */
