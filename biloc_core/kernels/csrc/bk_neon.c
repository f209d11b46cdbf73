/* bk_neon.c - the aarch64 NEON path (vcntq_u8 byte popcount; Advanced SIMD is mandatory on ARMv8-A). */
#include "bk_internal.h"

#ifdef BK_ARM64

#include <arm_neon.h>

/* byte counters hold at most 8 per step: fold into 64-bit lanes every 31 steps */
#define BK_NEON_CHUNK 31

static inline uint64x2_t bk_fold(uint8x16_t b) { return vpaddlq_u32(vpaddlq_u16(vpaddlq_u8(b))); }

static inline __attribute__((always_inline)) void bk_micro_neon_body(const int is_xor, const uint64_t *const *arows,
                                                                     int planes, size_t pstride,
                                                                     const uint64_t *panel, size_t kw, int32_t *P) {
    uint64x2_t q[BK_MR][4];
    int p, r, c;
    for (r = 0; r < BK_MR; ++r)
        for (c = 0; c < 4; ++c) q[r][c] = vdupq_n_u64(0);
    for (p = 0; p < planes; ++p) {
        const uint64_t *a[BK_MR];
        size_t k0;
        for (r = 0; r < BK_MR; ++r) a[r] = arows[r] + (size_t)p * pstride;
        for (k0 = 0; k0 < kw; k0 += BK_NEON_CHUNK) {
            const size_t k1 = k0 + BK_NEON_CHUNK < kw ? k0 + BK_NEON_CHUNK : kw;
            uint8x16_t b[BK_MR][4];
            size_t k;
            for (r = 0; r < BK_MR; ++r)
                for (c = 0; c < 4; ++c) b[r][c] = vdupq_n_u8(0);
            for (k = k0; k < k1; ++k) {
                const uint64_t *wp = panel + k * BK_NR;
                const uint64x2_t w0 = vld1q_u64(wp), w1 = vld1q_u64(wp + 2), w2 = vld1q_u64(wp + 4),
                                 w3 = vld1q_u64(wp + 6);
                for (r = 0; r < BK_MR; ++r) {
                    const uint64x2_t x = vdupq_n_u64(a[r][k]);
                    if (is_xor) {
                        b[r][0] = vaddq_u8(b[r][0], vcntq_u8(vreinterpretq_u8_u64(veorq_u64(x, w0))));
                        b[r][1] = vaddq_u8(b[r][1], vcntq_u8(vreinterpretq_u8_u64(veorq_u64(x, w1))));
                        b[r][2] = vaddq_u8(b[r][2], vcntq_u8(vreinterpretq_u8_u64(veorq_u64(x, w2))));
                        b[r][3] = vaddq_u8(b[r][3], vcntq_u8(vreinterpretq_u8_u64(veorq_u64(x, w3))));
                    } else {
                        b[r][0] = vaddq_u8(b[r][0], vcntq_u8(vreinterpretq_u8_u64(vandq_u64(x, w0))));
                        b[r][1] = vaddq_u8(b[r][1], vcntq_u8(vreinterpretq_u8_u64(vandq_u64(x, w1))));
                        b[r][2] = vaddq_u8(b[r][2], vcntq_u8(vreinterpretq_u8_u64(vandq_u64(x, w2))));
                        b[r][3] = vaddq_u8(b[r][3], vcntq_u8(vreinterpretq_u8_u64(vandq_u64(x, w3))));
                    }
                }
            }
            for (r = 0; r < BK_MR; ++r)
                for (c = 0; c < 4; ++c) q[r][c] = vaddq_u64(q[r][c], bk_fold(b[r][c]));
        }
    }
    for (r = 0; r < BK_MR; ++r)
        for (c = 0; c < 4; ++c) {
            P[r * BK_NR + 2 * c] = (int32_t)vgetq_lane_u64(q[r][c], 0);
            P[r * BK_NR + 2 * c + 1] = (int32_t)vgetq_lane_u64(q[r][c], 1);
        }
}

void bk_micro_neon(int op, const uint64_t *const *arows, int planes, size_t pstride, const uint64_t *panel, size_t kw,
                   int32_t *P) {
    if (op == BK_OP_XOR)
        bk_micro_neon_body(1, arows, planes, pstride, panel, kw, P);
    else
        bk_micro_neon_body(0, arows, planes, pstride, panel, kw, P);
}

uint64_t bk_stream_neon(const uint64_t *a, const uint64_t *b, size_t n, size_t reps) {
    uint64x2_t q = vdupq_n_u64(0);
    uint64_t tail = 0;
    const size_t nv = n / 8; /* 4 vectors per step */
    size_t r;
    for (r = 0; r < reps; ++r) {
        size_t s0, k;
        __asm__ __volatile__("" : "+r"(a), "+r"(b));
        for (s0 = 0; s0 < nv; s0 += BK_NEON_CHUNK) {
            const size_t s1 = s0 + BK_NEON_CHUNK < nv ? s0 + BK_NEON_CHUNK : nv;
            uint8x16_t c0 = vdupq_n_u8(0), c1 = c0, c2 = c0, c3 = c0;
            size_t s;
            for (s = s0; s < s1; ++s) {
                const uint64_t *pa = a + s * 8, *pb = b + s * 8;
                c0 = vaddq_u8(c0, vcntq_u8(vreinterpretq_u8_u64(veorq_u64(vld1q_u64(pa), vld1q_u64(pb)))));
                c1 = vaddq_u8(c1, vcntq_u8(vreinterpretq_u8_u64(veorq_u64(vld1q_u64(pa + 2), vld1q_u64(pb + 2)))));
                c2 = vaddq_u8(c2, vcntq_u8(vreinterpretq_u8_u64(veorq_u64(vld1q_u64(pa + 4), vld1q_u64(pb + 4)))));
                c3 = vaddq_u8(c3, vcntq_u8(vreinterpretq_u8_u64(veorq_u64(vld1q_u64(pa + 6), vld1q_u64(pb + 6)))));
            }
            q = vaddq_u64(q, vaddq_u64(vaddq_u64(bk_fold(c0), bk_fold(c1)), vaddq_u64(bk_fold(c2), bk_fold(c3))));
        }
        for (k = nv * 8; k < n; ++k) tail += (uint64_t)__builtin_popcountll(a[k] ^ b[k]);
    }
    return vgetq_lane_u64(q, 0) + vgetq_lane_u64(q, 1) + tail;
}

#else
typedef int bk_neon_unused; /* ISO C forbids an empty translation unit */
#endif /* BK_ARM64 */
