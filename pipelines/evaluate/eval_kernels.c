/* Per-point loops of the evaluators that numpy can only express as large candidate arrays.
 *
 * Built by pipelines/evaluate/native.py with -ffp-contract=off: no fused multiply-adds, so every
 * float product and sum is rounded on its own, exactly as the numpy float32 / float64 paths (and
 * the official SSE code) round them. Both functions give the numpy fallback's results bit for bit.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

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
    int32_t *next = malloc((size_t)n * sizeof(int32_t));
    if (!tab || !next) {
        free(tab);
        free(next);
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
                    free(tab);
                    free(next);
                    return -1;
                }
                for (uint64_t k = 0; k < 2 * size; k++) grown[k].head = -1;
                for (uint64_t k = 0; k < size; k++)
                    if (tab[k].head >= 0) *cell_find(grown, 2 * size - 1, tab[k].x, tab[k].y, tab[k].z) = tab[k];
                free(tab);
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
    free(tab);
    free(next);
    return kept;
}

/* ------------------------------------------------------------------------------------------------
 * ETH3D ClassifyPoint for points [lo, hi) of one scan, in float32 as the official code: for each
 * point p (scan frame) visit every scan point q in the grid cells of the point's box (azimuth cells
 * a0..a1 wrapped to [0, 2048), at most 2048 of them; inclination cells c0..c1), and for the relevant
 * ones (u.p >= 0 and |p - (u.p) u|^2 <= beam^2, u = q's direction) keep the smallest |q - p|^2 and
 * whether some relevant q has u.p < |q|. Three-term sums are Eigen's a0 + (a1 + a2).
 * Scan points of cell k are order[start[k] .. start[k+1]).
 */
#define CELLS_AZ 2048

static inline float dot3(const float *a, const float *b) { return a[0] * b[0] + (a[1] * b[1] + a[2] * b[2]); }

void beam_hits(int64_t lo, int64_t hi, const float *p, const float *beam2, const uint8_t *ok, const int64_t *a0,
               const int64_t *a1, const int64_t *c0, const int64_t *c1, const float *q, const float *qdir,
               const float *qn, const int64_t *order, const int64_t *start, float *d2min, uint8_t *front) {
    for (int64_t i = lo; i < hi; i++) {
        if (!ok[i]) continue;
        const float *pi = p + 3 * i;
        float b2 = beam2[i], best = d2min[i];
        uint8_t fr = front[i];
        int64_t na = a1[i] - a0[i] + 1;
        if (na > CELLS_AZ) na = CELLS_AZ;
        for (int64_t inc = c0[i]; inc <= c1[i]; inc++)
            for (int64_t k = 0; k < na; k++) {
                int64_t az = (a0[i] + k) % CELLS_AZ;
                if (az < 0) az += CELLS_AZ;
                int64_t cell = az + CELLS_AZ * inc;
                for (int64_t t = start[cell]; t < start[cell + 1]; t++) {
                    int64_t j = order[t];
                    const float *u = qdir + 3 * j;
                    float d = dot3(u, pi);
                    if (!(d >= 0)) continue;
                    float e[3] = {pi[0] - d * u[0], pi[1] - d * u[1], pi[2] - d * u[2]};
                    if (!(dot3(e, e) <= b2)) continue;
                    const float *qj = q + 3 * j;
                    float g[3] = {qj[0] - pi[0], qj[1] - pi[1], qj[2] - pi[2]};
                    float d2 = dot3(g, g);
                    if (d2 < best) best = d2;
                    if (d < qn[j]) fr = 1;
                }
            }
        d2min[i] = best;
        front[i] = fr;
    }
}

/* ------------------------------------------------------------------------------------------------
 * Dense ids of int64 keys in first-seen order: ids[i] = index of keys[i] among the distinct keys,
 * uniq[0 .. m) the distinct keys in that order; returns m, or -1 when memory runs out. (The caller
 * ranks the m distinct keys to get np.unique's sorted ids: a sort of m keys instead of n.)
 */
int64_t dense_ids(const int64_t *keys, int64_t n, int64_t *ids, int64_t *uniq) {
    uint64_t size = 1024;
    while (size < 2 * (uint64_t)n) size <<= 1;
    int64_t *slot_key = malloc(size * sizeof(int64_t));
    int64_t *slot_id = malloc(size * sizeof(int64_t));
    if (!slot_key || !slot_id) {
        free(slot_key);
        free(slot_id);
        return -1;
    }
    for (uint64_t k = 0; k < size; k++) slot_id[k] = -1;
    int64_t m = 0;
    for (int64_t i = 0; i < n; i++) {
        uint64_t h = (uint64_t)keys[i] * 0x9E3779B97F4A7C15ull;
        uint64_t k = (h ^ (h >> 29)) & (size - 1);
        while (slot_id[k] >= 0 && slot_key[k] != keys[i]) k = (k + 1) & (size - 1);
        if (slot_id[k] < 0) {
            slot_key[k] = keys[i];
            slot_id[k] = m;
            uniq[m++] = keys[i];
        }
        ids[i] = slot_id[k];
    }
    free(slot_key);
    free(slot_id);
    return m;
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
    int64_t *acc_pts = malloc((size_t)(n + 1) * sizeof(int64_t)), *val_pts = malloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *A = calloc((size_t)n_cells + 1, sizeof(int64_t)), *V = calloc((size_t)n_cells + 1, sizeof(int64_t));
    int64_t *stamp = malloc((size_t)(n_cells + 1) * sizeof(int64_t)), *touched = malloc((size_t)(2 * n + 1) * sizeof(int64_t));
    double *ratio = calloc((size_t)n_cells + 1, sizeof(double));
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
            free(fa);
            free(fv);
            rc = -1;
            goto done;
        }
        memcpy(fa, acc_start, (size_t)(K + 1) * sizeof(int64_t));
        memcpy(fv, val_start, (size_t)(K + 1) * sizeof(int64_t));
        for (int64_t i = 0; i < n; i++) {
            acc_pts[fa[first_acc[i]]++] = i;
            val_pts[fv[first_valid[i]]++] = i;
        }
        free(fa);
        free(fv);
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
    free(acc_start);
    free(val_start);
    free(acc_pts);
    free(val_pts);
    free(A);
    free(V);
    free(stamp);
    free(touched);
    free(ratio);
    return rc;
}
