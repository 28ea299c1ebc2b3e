/* Shared by the eval kernels (eval_kernels.c, eth3d_kernels.c); included, not compiled alone. */
#ifndef GOMVS_BIG_ALLOC_H
#define GOMVS_BIG_ALLOC_H

#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

/* Large work arrays: 2 MiB-aligned and marked for transparent huge pages, so that first touching
 * them costs one page fault per 2 MiB instead of per 4 KiB (at 2 M points the kernels' buffers
 * come to ~600 MB, and 4 KiB faults were ~0.5 s of system time).
 *
 * Freed with big_free(), a block is kept for the next big_alloc() of a size it fits (up to twice
 * as large), at most BIG_KEEP bytes in all, until big_release(): an evaluation sorts 2 M keys ten
 * times, and a fresh block costs the kernel's zeroing of every page on first touch (perf: a quarter
 * of an ETH3D evaluation's CPU time). Reused blocks are not zeroed (big_zeroed() is). big_free() of
 * any other pointer (malloc, calloc, NULL) is free(). */
#define BIG_SLOTS 32
#define BIG_KEEP ((size_t)768 << 20)

static struct {
    void *p;
    size_t cap;
    int used;
} big_slot[BIG_SLOTS];
static size_t big_kept; /* bytes in kept, unused blocks */
static pthread_mutex_t big_lock = PTHREAD_MUTEX_INITIALIZER;

static inline void *big_alloc(size_t bytes) {
    if (bytes < ((size_t)4 << 20)) return malloc(bytes ? bytes : 1);
    size_t align = (size_t)2 << 20, size = (bytes + align - 1) & ~(align - 1);
    pthread_mutex_lock(&big_lock);
    int best = -1;
    for (int i = 0; i < BIG_SLOTS; i++)
        if (big_slot[i].p && !big_slot[i].used && big_slot[i].cap >= size && big_slot[i].cap / 2 <= size &&
            (best < 0 || big_slot[i].cap < big_slot[best].cap))
            best = i;
    if (best >= 0) {
        big_slot[best].used = 1;
        big_kept -= big_slot[best].cap;
        pthread_mutex_unlock(&big_lock);
        return big_slot[best].p;
    }
    pthread_mutex_unlock(&big_lock);
    void *p = NULL;
    if (posix_memalign(&p, align, size)) return NULL;
#ifdef MADV_HUGEPAGE
    madvise(p, size, MADV_HUGEPAGE);
#endif
    pthread_mutex_lock(&big_lock);
    int slot = -1;
    for (int i = 0; i < BIG_SLOTS && slot < 0; i++)
        if (!big_slot[i].p) slot = i;
    for (int i = 0; i < BIG_SLOTS && slot < 0; i++) /* full: drop a kept block for this one */
        if (!big_slot[i].used) {
            free(big_slot[i].p);
            big_kept -= big_slot[i].cap;
            slot = i;
        }
    if (slot >= 0) big_slot[slot].p = p, big_slot[slot].cap = size, big_slot[slot].used = 1;
    pthread_mutex_unlock(&big_lock); /* (no slot: all 32 in use; this block is simply freed later) */
    return p;
}

static inline void big_free(void *p) {
    if (!p) return;
    pthread_mutex_lock(&big_lock);
    for (int i = 0; i < BIG_SLOTS; i++)
        if (big_slot[i].p == p) {
            if (big_kept + big_slot[i].cap <= BIG_KEEP) {
                big_slot[i].used = 0;
                big_kept += big_slot[i].cap;
                pthread_mutex_unlock(&big_lock);
                return;
            }
            big_slot[i].p = NULL;
            break;
        }
    pthread_mutex_unlock(&big_lock);
    free(p);
}

/* Free the kept blocks (blocks in use stay theirs). */
static inline void big_release(void) {
    pthread_mutex_lock(&big_lock);
    for (int i = 0; i < BIG_SLOTS; i++)
        if (big_slot[i].p && !big_slot[i].used) {
            free(big_slot[i].p);
            big_slot[i].p = NULL;
        }
    big_kept = 0;
    pthread_mutex_unlock(&big_lock);
}

static inline void *big_zeroed(size_t count, size_t item) {
    void *p = big_alloc(count * item);
    if (p) memset(p, 0, count * item);
    return p;
}

#endif
