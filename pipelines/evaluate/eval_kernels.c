/* Per-point loops of the evaluators that numpy can only express as large candidate arrays.
 *
 * Built by pipelines/evaluate/native.py with -ffp-contract=off: no fused multiply-adds, so every
 * float product and sum is rounded on its own, exactly as the numpy float32 / float64 paths (and
 * the official SSE code) round them. Each gives the numpy fallback's results bit for bit (the sorts:
 * np.argsort(kind="stable") and np.unique's ids).
 */
#include <errno.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <unistd.h>

#include "big_alloc.h"

/* ------------------------------------------------------------------------------------------------
 * DTU reducePts_haa: walk the points in `order`; a point is kept iff no point kept before it lies
 * within dst, the squared distance ((dx*dx + dy*dy) + dz*dz) compared with dst*dst as the KD-tree
 * radius searches (sklearn, scipy) compare it. Kept points are filed in a hash of cubic cells of
 * side slightly above dst, so that every kept point within dst of a point is in the 27 cells around
 * it. Returns the number kept, or -1 if the cloud is too wide for 32-bit cell coordinates or memory
 * runs out (the caller then takes the numpy path).
 */
typedef struct {
    int32_t x, y, z;
    int32_t head; /* first kept point of the cell, -1 when the slot is empty */
} cell_t;

static uint64_t cell_hash(int32_t x, int32_t y, int32_t z) {
    uint64_t h = (uint64_t)(uint32_t)x * 0x9E3779B97F4A7C15ull;
    h ^= (uint64_t)(uint32_t)y * 0xC2B2AE3D27D4EB4Full + (h >> 29);
    h ^= (uint64_t)(uint32_t)z * 0x165667B19E3779F9ull + (h >> 31);
    return h ^ (h >> 32);
}

static cell_t *cell_find(cell_t *tab, uint64_t mask, int32_t x, int32_t y, int32_t z) {
    uint64_t k = cell_hash(x, y, z) & mask;
    while (tab[k].head >= 0 && (tab[k].x != x || tab[k].y != y || tab[k].z != z)) k = (k + 1) & mask;
    return &tab[k];
}

static const int NBR[27][3] = {
    {0, 0, 0},   {1, 0, 0},   {-1, 0, 0},  {0, 1, 0},   {0, -1, 0},  {0, 0, 1},   {0, 0, -1},
    {1, 1, 0},   {1, -1, 0},  {-1, 1, 0},  {-1, -1, 0}, {1, 0, 1},   {1, 0, -1},  {-1, 0, 1},
    {-1, 0, -1}, {0, 1, 1},   {0, 1, -1},  {0, -1, 1},  {0, -1, -1}, {1, 1, 1},   {1, 1, -1},
    {1, -1, 1},  {1, -1, -1}, {-1, 1, 1},  {-1, 1, -1}, {-1, -1, 1}, {-1, -1, -1}};

int64_t greedy_thin(const double *p, int64_t n, const int64_t *order, double dst, uint8_t *keep) {
    if (n <= 0) return 0;
    if (n > INT32_MAX - 1) return -1;
    double lo[3] = {p[0], p[1], p[2]}, hi[3] = {p[0], p[1], p[2]};
    for (int64_t i = 0; i < n; i++)
        for (int a = 0; a < 3; a++) {
            double v = p[3 * i + a];
            if (v < lo[a]) lo[a] = v;
            if (v > hi[a]) hi[a] = v;
        }
    /* side 1.001 dst: two points within dst differ by at most one cell even after the rounding of
     * (x - lo) / side, which is far below 0.001 cells for any cell index below 2^31 */
    double side = dst * 1.001, r2 = dst * dst;
    for (int a = 0; a < 3; a++)
        if (!(dst > 0) || (hi[a] - lo[a]) / side > 2.0e9) return -1;
    /* the table grows with the kept cells (kept at most half full): a small table stays in cache */
    uint64_t size = 1024, used = 0;
    cell_t *tab = malloc(size * sizeof(cell_t));
    int32_t *next = big_alloc((size_t)n * sizeof(int32_t));
    if (!tab || !next) {
        big_free(tab);
        big_free(next);
        return -1;
    }
    for (uint64_t k = 0; k < size; k++) tab[k].head = -1;
    memset(keep, 0, (size_t)n);
    int64_t kept = 0;
    for (int64_t t = 0; t < n; t++) {
        /* the walk jumps randomly through memory: fetch the point 16 steps ahead and the own-cell
         * slot of the point 8 steps ahead early (2-3x faster on a 2 M-point cloud) */
        if (t + 16 < n) __builtin_prefetch(p + 3 * order[t + 16]);
        if (t + 8 < n) {
            const double *pf = p + 3 * order[t + 8];
            int32_t f[3];
            for (int a = 0; a < 3; a++) f[a] = (int32_t)floor((pf[a] - lo[a]) / side);
            __builtin_prefetch(&tab[cell_hash(f[0], f[1], f[2]) & (size - 1)]);
        }
        int64_t i = order[t];
        const double *pi = p + 3 * i;
        int32_t c[3];
        for (int a = 0; a < 3; a++) c[a] = (int32_t)floor((pi[a] - lo[a]) / side);
        int close = 0;
        /* the point's own cell first, then the 6 face neighbours, then the rest: in a dense cloud
         * the point that removes this one is usually found in the first few lookups */
        for (int m = 0; m < 27 && !close; m++) {
            int dx = NBR[m][0], dy = NBR[m][1], dz = NBR[m][2];
            cell_t *e = cell_find(tab, size - 1, c[0] + dx, c[1] + dy, c[2] + dz);
            for (int32_t j = e->head; j >= 0; j = next[j]) {
                const double *pj = p + 3 * (int64_t)j;
                double ex = pi[0] - pj[0], ey = pi[1] - pj[1], ez = pi[2] - pj[2];
                if ((ex * ex + ey * ey) + ez * ez <= r2) {
                    close = 1;
                    break;
                }
            }
        }
        if (close) continue;
        cell_t *e = cell_find(tab, size - 1, c[0], c[1], c[2]);
        if (e->head < 0) {
            if (2 * (used + 1) > size) {
                cell_t *grown = malloc(2 * size * sizeof(cell_t));
                if (!grown) {
                    big_free(tab);
                    big_free(next);
                    return -1;
                }
                for (uint64_t k = 0; k < 2 * size; k++) grown[k].head = -1;
                for (uint64_t k = 0; k < size; k++)
                    if (tab[k].head >= 0) *cell_find(grown, 2 * size - 1, tab[k].x, tab[k].y, tab[k].z) = tab[k];
                big_free(tab);
                tab = grown;
                size *= 2;
                e = cell_find(tab, size - 1, c[0], c[1], c[2]);
            }
            used++;
            e->x = c[0];
            e->y = c[1];
            e->z = c[2];
        }
        next[i] = e->head;
        e->head = (int32_t)i;
        keep[i] = 1;
        kept++;
    }
    big_free(tab);
    big_free(next);
    return kept;
}

/* ------------------------------------------------------------------------------------------------
 * Stable LSD radix argsort of n uint64 keys (np.argsort(kind="stable")): order[0 .. n). Passes of 8
 * bits over the bits the largest key uses, on (key, index) pairs so every pass streams through
 * memory. Returns 0, or -1 when memory runs out.
 */
int64_t radix_argsort(const uint64_t *keys, int64_t n, int64_t *order) {
    uint64_t top = 0;
    for (int64_t i = 0; i < n; i++) top |= keys[i];
    int bits = 0;
    while (bits < 64 && (top >> bits)) bits++;
    for (int64_t i = 0; i < n; i++) order[i] = i;
    if (bits == 0 || n < 2) return 0;
    uint64_t *ka = big_alloc((size_t)n * sizeof(uint64_t)), *kb = big_alloc((size_t)n * sizeof(uint64_t));
    int64_t *ib = big_alloc((size_t)n * sizeof(int64_t));
    int64_t *count = malloc(257 * sizeof(int64_t));
    if (!ka || !kb || !ib || !count) {
        big_free(ka), big_free(kb), big_free(ib), big_free(count);
        return -1;
    }
    memcpy(ka, keys, (size_t)n * sizeof(uint64_t));
    uint64_t *kin = ka, *kout = kb;
    int64_t *iin = order, *iout = ib;
    for (int shift = 0; shift < bits; shift += 8) {
        memset(count, 0, 257 * sizeof(int64_t));
        for (int64_t i = 0; i < n; i++) count[((kin[i] >> shift) & 255) + 1]++;
        for (int d = 0; d < 256; d++) count[d + 1] += count[d];
        for (int64_t i = 0; i < n; i++) {
            int64_t t = count[(kin[i] >> shift) & 255]++;
            kout[t] = kin[i];
            iout[t] = iin[i];
        }
        uint64_t *kt = kin;
        kin = kout, kout = kt;
        int64_t *it = iin;
        iin = iout, iout = it;
    }
    if (iin != order) memcpy(order, iin, (size_t)n * sizeof(int64_t));
    big_free(ka), big_free(kb), big_free(ib), big_free(count);
    return 0;
}

/* ------------------------------------------------------------------------------------------------
 * A spatial order of float points p [n,3]: by cubes of side `cell`, row-major (x, then y, then z),
 * points of one cube in input order. Returns 0, -1 (memory) or -2 (too wide a cloud for 64-bit keys,
 * or coordinates that are not finite: the numpy path decides).
 */
int64_t spatial_order32(const float *p, int64_t n, double cell, int64_t *order) {
    if (n <= 0) return 0;
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t i = 0; i < 3 * n; i++) {
        double v = p[i];
        int a = (int)(i % 3);
        if (!(v == v) || isinf(v)) return -2;
        if (v < lo[a]) lo[a] = v;
        if (v > hi[a]) hi[a] = v;
    }
    double cells = 1;
    uint64_t dim[3];
    for (int a = 0; a < 3; a++) {
        dim[a] = (uint64_t)floor((hi[a] - lo[a]) / cell) + 1;
        cells *= (double)dim[a];
    }
    if (!(cell > 0) || cells > 4e18) return -2;
    uint64_t *key = big_alloc((size_t)n * sizeof(uint64_t));
    if (!key) return -1;
    for (int64_t i = 0; i < n; i++) {
        uint64_t c[3];
        for (int a = 0; a < 3; a++) {
            c[a] = (uint64_t)floor(((double)p[3 * i + a] - lo[a]) / cell);
            if (c[a] >= dim[a]) c[a] = dim[a] - 1;
        }
        key[i] = (c[0] * dim[1] + c[1]) * dim[2] + c[2];
    }
    int64_t rc = radix_argsort(key, n, order);
    big_free(key);
    return rc;
}

/* ------------------------------------------------------------------------------------------------
 * ETH3D voxel cells of float points p [n,3]: floor(p * inv + shift), two float roundings as
 * CalcCellCoordinates, and ids[i] = the rank of point i's cell among the distinct cells in
 * lexicographic (x, y, z) order: np.unique's inverse of the cell keys. Returns the number of cells,
 * or -1 (memory) / -2 (a coordinate too large or not finite for 64-bit keys: the numpy path decides).
 */
int64_t cell_ids(const float *p, int64_t n, float inv, float shift, int64_t *ids) {
    if (n <= 0) return 0;
    int64_t lo[3], hi[3];
    for (int a = 0; a < 3; a++) lo[a] = INT64_MAX, hi[a] = INT64_MIN;
    for (int64_t i = 0; i < 3 * n; i++) {
        float v = floorf(p[i] * inv + shift);
        if (!(v > -1e15f && v < 1e15f)) return -2;
        int64_t c = (int64_t)v;
        int a = (int)(i % 3);
        if (c < lo[a]) lo[a] = c;
        if (c > hi[a]) hi[a] = c;
    }
    double cells = 1;
    for (int a = 0; a < 3; a++) cells *= (double)(hi[a] - lo[a] + 1);
    if (cells > 4e18) return -2;
    uint64_t dy = (uint64_t)(hi[1] - lo[1] + 1), dz = (uint64_t)(hi[2] - lo[2] + 1);
    uint64_t *key = big_alloc((size_t)n * sizeof(uint64_t));
    int64_t *order = big_alloc((size_t)n * sizeof(int64_t));
    if (!key || !order) {
        big_free(key), big_free(order);
        return -1;
    }
    for (int64_t i = 0; i < n; i++) {
        const float *q = p + 3 * i;
        uint64_t c0 = (uint64_t)((int64_t)floorf(q[0] * inv + shift) - lo[0]);
        uint64_t c1 = (uint64_t)((int64_t)floorf(q[1] * inv + shift) - lo[1]);
        uint64_t c2 = (uint64_t)((int64_t)floorf(q[2] * inv + shift) - lo[2]);
        key[i] = (c0 * dy + c1) * dz + c2;
    }
    if (radix_argsort(key, n, order) < 0) {
        big_free(key), big_free(order);
        return -1;
    }
    int64_t m = 0;
    for (int64_t t = 0; t < n; t++) {
        if (t && key[order[t]] != key[order[t - 1]]) m++;
        ids[order[t]] = m;
    }
    big_free(key), big_free(order);
    return m + 1;
}

/* ------------------------------------------------------------------------------------------------
 * ETH3D accuracy at K ascending tolerances for one voxel grid (see eth3d.accuracy_sweep): point i
 * lies in cell[i] in [0, n_cells), is accurate from tolerance first_acc[i] on and valid from
 * first_valid[i] on (K: never). Adds to total[k] the sum over cells with valid points of
 * float(accurate) / float(valid), and to cells[k] the number of such cells. The tolerances are
 * swept upwards; only the cells of the points that change at k are updated. Returns -1 when memory
 * runs out.
 */
int64_t accuracy_sweep(int64_t n, const int64_t *cell, int64_t n_cells, const int64_t *first_acc,
                       const int64_t *first_valid, int64_t K, double *total, double *cells) {
    int64_t *acc_start = calloc((size_t)K + 2, sizeof(int64_t)), *val_start = calloc((size_t)K + 2, sizeof(int64_t));
    int64_t *acc_pts = big_alloc((size_t)(n + 1) * sizeof(int64_t)), *val_pts = big_alloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *A = big_zeroed((size_t)n_cells + 1, sizeof(int64_t)), *V = big_zeroed((size_t)n_cells + 1, sizeof(int64_t));
    int64_t *stamp = big_alloc((size_t)(n_cells + 1) * sizeof(int64_t)), *touched = big_alloc((size_t)(2 * n + 1) * sizeof(int64_t));
    double *ratio = big_zeroed((size_t)n_cells + 1, sizeof(double));
    int64_t rc = 0;
    if (!acc_start || !val_start || !acc_pts || !val_pts || !A || !V || !stamp || !touched || !ratio) {
        rc = -1;
        goto done;
    }
    /* counting sort of the points by their first index (buckets 0..K) */
    for (int64_t i = 0; i < n; i++) {
        acc_start[first_acc[i] + 1]++;
        val_start[first_valid[i] + 1]++;
    }
    for (int64_t k = 0; k <= K; k++) {
        acc_start[k + 1] += acc_start[k];
        val_start[k + 1] += val_start[k];
    }
    {
        int64_t *fa = malloc((size_t)(K + 1) * sizeof(int64_t)), *fv = malloc((size_t)(K + 1) * sizeof(int64_t));
        if (!fa || !fv) {
            big_free(fa);
            big_free(fv);
            rc = -1;
            goto done;
        }
        memcpy(fa, acc_start, (size_t)(K + 1) * sizeof(int64_t));
        memcpy(fv, val_start, (size_t)(K + 1) * sizeof(int64_t));
        for (int64_t i = 0; i < n; i++) {
            acc_pts[fa[first_acc[i]]++] = i;
            val_pts[fv[first_valid[i]]++] = i;
        }
        big_free(fa);
        big_free(fv);
    }
    for (int64_t c = 0; c < n_cells; c++) stamp[c] = -1;
    double run_sum = 0.0;
    int64_t run_cells = 0;
    for (int64_t k = 0; k < K; k++) {
        int64_t m = 0;
        for (int64_t t = val_start[k]; t < val_start[k + 1]; t++) {
            int64_t c = cell[val_pts[t]];
            if (V[c]++ == 0) run_cells++;
            if (stamp[c] != k) {
                stamp[c] = k;
                touched[m++] = c;
            }
        }
        for (int64_t t = acc_start[k]; t < acc_start[k + 1]; t++) {
            int64_t c = cell[acc_pts[t]];
            A[c]++;
            if (stamp[c] != k) {
                stamp[c] = k;
                touched[m++] = c;
            }
        }
        for (int64_t t = 0; t < m; t++) {
            int64_t c = touched[t];
            double r = (double)((float)A[c] / (float)V[c]);
            run_sum += r - ratio[c];
            ratio[c] = r;
        }
        total[k] += run_sum;
        cells[k] += (double)run_cells;
    }
done:
    big_free(acc_start);
    big_free(val_start);
    big_free(acc_pts);
    big_free(val_pts);
    big_free(A);
    big_free(V);
    big_free(stamp);
    big_free(touched);
    big_free(ratio);
    return rc;
}

/* ------------------------------------------------------------------------------------------------
 * The vertex records of an error-coloured PLY (x, y, z float32, red, green, blue uint8: 15 bytes,
 * little-endian as the host), written to the open file `fd` in chunks, so no [N] record array is
 * built: colour i is palette[classes[i]] (3 bytes each) or, with classes NULL, rgb[3i..3i+2].
 * Returns 0, -errno of a failed write(), or -EINVAL for a class beyond n_classes.
 */
#define VERTEX_BYTES 15
#define VERTEX_CHUNK 65536

int64_t write_vertices(int64_t fd, const float *xyz, int64_t n, const uint8_t *classes, const uint8_t *palette,
                       int64_t n_classes, const uint8_t *rgb) {
    uint8_t *buf = malloc((size_t)VERTEX_CHUNK * VERTEX_BYTES);
    if (!buf)
        return -ENOMEM;
    int64_t err = 0;
    for (int64_t lo = 0; lo < n && !err; lo += VERTEX_CHUNK) {
        int64_t hi = lo + VERTEX_CHUNK < n ? lo + VERTEX_CHUNK : n;
        uint8_t *o = buf;
        for (int64_t i = lo; i < hi; i++, o += VERTEX_BYTES) {
            const uint8_t *c;
            if (classes) {
                if (classes[i] >= n_classes) {
                    err = -EINVAL;
                    break;
                }
                c = palette + 3 * (int64_t)classes[i];
            } else {
                c = rgb + 3 * i;
            }
            memcpy(o, xyz + 3 * i, 12);
            o[12] = c[0], o[13] = c[1], o[14] = c[2];
        }
        size_t left = (size_t)(o - buf);
        const uint8_t *at = buf;
        while (!err && left) {
            ssize_t w = write((int)fd, at, left);
            if (w < 0 && errno == EINTR)
                continue;
            if (w <= 0) {
                err = w < 0 ? -errno : -EIO;
                break;
            }
            at += w, left -= (size_t)w;
        }
    }
    big_free(buf);
    return err;
}

/* Free the work arrays kept for reuse (big_alloc.h); called when an evaluation ends. */
void eval_release(void) { big_release(); }
