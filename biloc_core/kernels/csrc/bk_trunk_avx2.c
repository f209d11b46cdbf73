/* bk_trunk_avx2.c - bk_trunk.c's compute functions compiled for the avx2 path (target avx2), so that their elementwise
 * loops vectorise at its width. Same source, same operation order: the same bits as the portable build. */
#include "bk_internal.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

#if defined(BK_X86) && defined(__GNUC__)
#ifdef __clang__
#pragma clang attribute push(__attribute__((target("avx2"))), apply_to = function)
#else
#pragma GCC target("avx2")
#endif
#define BK_TRUNK_CLONE 1
#define BK_TRUNK_SUFFIX _avx2
#include "bk_trunk.c"
#ifdef __clang__
#pragma clang attribute pop
#endif
#else
typedef int bk_trunk_avx2_unused; /* ISO C forbids an empty translation unit */
#endif
