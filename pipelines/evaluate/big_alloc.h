/* Shared by the eval kernels (eval_kernels.c, eth3d_kernels.c); included, not compiled alone. */
#ifndef GOMVS_BIG_ALLOC_H
#define GOMVS_BIG_ALLOC_H

#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

/* Large work arrays: 2 MiB-aligned and marked for transparent huge pages, so that first touching
 * them costs one page fault per 2 MiB instead of per 4 KiB (at 2 M points the kernels' buffers
 * come to ~600 MB, and 4 KiB faults were ~0.5 s of system time). free() releases them. */
static inline void *big_alloc(size_t bytes) {
    if (bytes < ((size_t)4 << 20)) return malloc(bytes ? bytes : 1);
    size_t align = (size_t)2 << 20, size = (bytes + align - 1) & ~(align - 1);
    void *p = NULL;
    if (posix_memalign(&p, align, size)) return NULL;
#ifdef MADV_HUGEPAGE
    madvise(p, size, MADV_HUGEPAGE);
#endif
    return p;
}

static inline void *big_zeroed(size_t count, size_t item) {
    void *p = big_alloc(count * item);
    if (p) memset(p, 0, count * item);
    return p;
}

#endif
