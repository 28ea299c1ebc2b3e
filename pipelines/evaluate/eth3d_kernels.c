/* ETH3D's accuracy loop (ClassifyPoint) against one laser scan, as C loops over packed arrays.
 *
 * Built by pipelines/evaluate/native.py with -ffp-contract=off, like eval_kernels.c: every float
 * product and sum is rounded on its own, in the official order (eth3d_float.py spells out each rule;
 * these loops repeat those numpy float32 operations one for one). The transcendental functions run in
 * double and round once to float, as the numpy path does.
 *
 * scan_grid files a scan's points by their cell of the 2048 x 1024 azimuth / inclination grid into
 * one packed array (point, direction, norm per record; a cell's points contiguous), so that the
 * per-point loop of classify reads each candidate cell as one run of memory.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

#include "big_alloc.h"

#define CELLS_AZ 2048
#define CELLS_INC 1024
#define PACK 8 /* floats per scan record: qx qy qz, ux uy uz (q / |q|), |q|, padding */

typedef struct {
    float ext_az, ext_inc, pi; /* float(2 pi / 2048), float(pi / 1024), float(pi) */
} grid_t;

static inline float sum3(float a0, float a1, float a2) { return a0 + (a1 + a2); } /* Eigen's order */

static inline int64_t cell_az(float a, const grid_t *g) {
    float f = a / g->ext_az;
    return (int64_t)truncf(f) - (f < 0); /* static_cast<int> then the "< 0" correction */
}

static inline int64_t cell_inc(float a, const grid_t *g) {
    float f = a / g->ext_inc;
    if (f != f) f = 0; /* np.nan_to_num */
    int64_t i = (int64_t)truncf(f);
    i -= (i < 0);
    return i < 0 ? 0 : (i > CELLS_INC - 1 ? CELLS_INC - 1 : i);
}

static inline double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* Points q [n,3] (scanner frame) -> pack [m, PACK] sorted by grid cell (stable), start [2048*1024+1]
 * with cell k's records at pack[start[k] .. start[k+1]); points with |q| = 0 (or NaN) are dropped.
 * Returns m, or -1 when memory runs out. */
int64_t scan_grid(const float *q, int64_t n, float ext_az, float ext_inc, float *pack, int64_t *start) {
    const grid_t g = {ext_az, ext_inc, 0};
    int64_t ncell = (int64_t)CELLS_AZ * CELLS_INC;
    int32_t *key = big_alloc((size_t)(n + 1) * sizeof(int32_t));
    if (!key) return -1;
    memset(start, 0, (size_t)(ncell + 1) * sizeof(int64_t));
    for (int64_t i = 0; i < n; i++) {
        const float *p = q + 3 * i;
        float r = sqrtf(sum3(p[0] * p[0], p[1] * p[1], p[2] * p[2]));
        if (!(r > 0)) {
            key[i] = -1;
            continue;
        }
        float az = (float)atan2((double)p[1], (double)p[0]);
        float inc = (float)acos(clampd((double)(p[2] / r), -1, 1));
        int64_t a = cell_az(az, &g) % CELLS_AZ;
        if (a < 0) a += CELLS_AZ;
        key[i] = (int32_t)(a + CELLS_AZ * cell_inc(inc, &g));
        start[key[i] + 1]++;
    }
    for (int64_t k = 0; k < ncell; k++) start[k + 1] += start[k];
    int64_t *fill = big_alloc((size_t)ncell * sizeof(int64_t));
    if (!fill) {
        big_free(key);
        return -1;
    }
    memcpy(fill, start, (size_t)ncell * sizeof(int64_t));
    for (int64_t i = 0; i < n; i++) {
        if (key[i] < 0) continue;
        const float *p = q + 3 * i;
        float r = sqrtf(sum3(p[0] * p[0], p[1] * p[1], p[2] * p[2]));
        float *o = pack + PACK * fill[key[i]]++;
        o[0] = p[0], o[1] = p[1], o[2] = p[2];
        o[3] = p[0] / r, o[4] = p[1] / r, o[5] = p[2] / r; /* Eigen's normalized(): q / |q| */
        o[6] = r, o[7] = 0;
    }
    int64_t m = start[ncell];
    big_free(fill);
    big_free(key);
    return m;
}

/* ClassifyPoint for the reconstruction points [lo, hi) of p [n,3] (global frame) against one scan:
 * p_s = R^T p + R^T (-t) (M: the 3x3 R^T row-major, then R^T (-t)); beam = r0 + |p_s| tan(div);
 * the candidate cells are those of p_s's box on the grid (the official bounds, with its integer
 * truncations); a scan point q (direction u) is relevant if u.p_s >= 0 and |p_s - (u.p_s) u|^2 <=
 * beam^2. Lowers d2min[i] to the smallest relevant |q - p_s|^2 and sets front[i] if a relevant q
 * has u.p_s < |q|. Points within 1e-9 of the scanner have no direction and stay unobserved. */
void classify(int64_t lo, int64_t hi, const float *p, const float *M, float r0, float tan_div, float ext_az,
              float ext_inc, float pi, const float *pack, const int64_t *start, float *d2min, uint8_t *front) {
    const grid_t g = {ext_az, ext_inc, pi};
    for (int64_t i = lo; i < hi; i++) {
        const float *pg = p + 3 * i;
        float s[3];
        for (int a = 0; a < 3; a++) s[a] = sum3(pg[0] * M[3 * a], pg[1] * M[3 * a + 1], pg[2] * M[3 * a + 2]) + M[9 + a];
        float r = sqrtf(sum3(s[0] * s[0], s[1] * s[1], s[2] * s[2]));
        if (!(r > 1e-9f)) continue;
        float beam = r0 + r * tan_div, b2 = beam * beam;
        float az = (float)atan2((double)s[1], (double)s[0]);
        float inc = (float)acos(clampd((double)(s[2] / r), -1, 1));
        float rh = sqrtf(s[0] * s[0] + s[1] * s[1]);
        int all = beam >= r;
        float vert = all ? pi : (float)asin(clampd((double)(beam / r), 0, 1));
        float horiz = (all || beam >= rh) ? pi : (float)asin(clampd((double)(beam / rh), 0, 1));
        int64_t a0 = cell_az(az - horiz, &g), a1 = cell_az(az + horiz, &g);
        int64_t c0 = cell_inc(inc - vert, &g), c1 = cell_inc(inc + vert, &g);
        int64_t na = a1 - a0 + 1;
        if (na > CELLS_AZ) na = CELLS_AZ; /* a box wider than the circle visits each cell once */
        int64_t a_first = a0 % CELLS_AZ;
        if (a_first < 0) a_first += CELLS_AZ;
        float best = d2min[i];
        uint8_t fr = front[i];
        for (int64_t c = c0; c <= c1; c++) {
            const int64_t *row = start + CELLS_AZ * c;
            for (int64_t k = 0, az_k = a_first; k < na; k++, az_k = (az_k + 1 == CELLS_AZ ? 0 : az_k + 1)) {
                const float *e = pack + PACK * row[az_k + 1];
                for (const float *o = pack + PACK * row[az_k]; o < e; o += PACK) {
                    float d = sum3(o[3] * s[0], o[4] * s[1], o[5] * s[2]);
                    if (!(d >= 0)) continue;
                    float ex = s[0] - d * o[3], ey = s[1] - d * o[4], ez = s[2] - d * o[5];
                    if (!(sum3(ex * ex, ey * ey, ez * ez) <= b2)) continue;
                    float gx = o[0] - s[0], gy = o[1] - s[1], gz = o[2] - s[2];
                    float d2 = sum3(gx * gx, gy * gy, gz * gz);
                    if (d2 < best) best = d2;
                    if (d < o[6]) fr = 1;
                }
            }
        }
        d2min[i] = best;
        front[i] = fr;
    }
}

/* ------------------------------------------------------------------------------------------------
 * Completeness: the nearest reconstruction point of each GT point, exactly (the smallest float
 * ((dx*dx + dy*dy) + dz*dz), FLANN's L2_Simple), from a hash grid of cubes of side h.
 *
 * nn_build files the reference points r [n,3] by cube (coordinates floor((r - origin) / h), in
 * [0, dim) per axis; points outside that box are left out): sorted [n,3] the points cube
 * by cube, key [u] the cube keys ascending, start [u+1] their runs, tab [size] (a power of two, at
 * least 2u) an open-addressing table of cube indices (-1 empty).
 */
static inline uint64_t nn_key(uint64_t x, uint64_t y, uint64_t z, const uint64_t *dim) {
    return (x * dim[1] + y) * dim[2] + z; /* row-major: few key bits, so the radix sort takes few passes */
}

static inline uint64_t nn_slot(uint64_t key, uint64_t mask) {
    uint64_t h = key * 0x9E3779B97F4A7C15ull;
    return (h ^ (h >> 31)) & mask;
}

/* The cube keys [n] of r [n,3] (the caller sorts them: eval_kernels.c radix_argsort); points
 * outside the box get the key dim0 * dim1 * dim2, one past every cube, and so sort last. */
void nn_keys(const float *r, int64_t n, double h, const double *origin, const uint64_t *dim, uint64_t *k) {
    const uint64_t outside = dim[0] * dim[1] * dim[2];
    for (int64_t i = 0; i < n; i++) {
        uint64_t c[3];
        int in = 1;
        for (int a = 0; a < 3; a++) {
            double f = floor(((double)r[3 * i + a] - origin[a]) / h);
            in &= (f >= 0) & (f < (double)dim[a]); /* false for NaN too */
            c[a] = in ? (uint64_t)f : 0;
        }
        k[i] = in ? nn_key(c[0], c[1], c[2], dim) : outside;
    }
}

/* The grid from the keys k [n] and their stable ascending order; returns u. */
int64_t nn_build(const float *r, int64_t n, const uint64_t *k, const int64_t *order, const uint64_t *dim,
                 float *sorted, uint64_t *key, int64_t *start, int64_t *tab, int64_t size) {
    const uint64_t outside = dim[0] * dim[1] * dim[2];
    int64_t u = 0;
    for (int64_t t = 0; t < n; t++) {
        int64_t i = order[t];
        if (k[i] == outside) { /* the points outside the box, last in the order: not filed */
            n = t;
            break;
        }
        if (t == 0 || k[i] != key[u - 1]) {
            key[u] = k[i];
            start[u++] = t;
        }
        memcpy(sorted + 3 * t, r + 3 * i, 3 * sizeof(float));
    }
    start[u] = n;
    for (int64_t s = 0; s < size; s++) tab[s] = -1;
    for (int64_t c = 0; c < u; c++) {
        uint64_t s = nn_slot(key[c], (uint64_t)size - 1);
        while (tab[s] >= 0) s = (s + 1) & ((uint64_t)size - 1);
        tab[s] = c;
    }
    return u;
}

/* For the queries [lo, hi) of q [m,3]: d2[i] = the smallest float squared distance to a reference
 * point, found by visiting cube rings of growing Chebyshev distance around q's cube (skipping cubes
 * whose nearest face is farther than the best point so far). After ring k
 * every unvisited point is at least k*h + margin away (margin: q's distance to its cube's nearest
 * face), so the search stops once the best d2 is below that (with a 1e-5 relative margin for the
 * float rounding of d2) or that bound exceeds radius (farther points do not count). A query with no
 * point in its own and the 26 neighbouring cubes is left to the caller: far[i] = 1 (holes in the
 * reconstruction; the caller asks a KD-tree). */
void nn_query(int64_t lo, int64_t hi, const float *q, const float *sorted, const uint64_t *key, const int64_t *start,
              const int64_t *tab, int64_t size, double h, const double *origin, const uint64_t *dim, double radius,
              float *d2, uint8_t *far) {
    const uint64_t mask = (uint64_t)size - 1;
    for (int64_t i = lo; i < hi; i++) {
        const float *p = q + 3 * i;
        int64_t c[3];
        double lo_gap[3], hi_gap[3], margin = h; /* distances to the cube's lower / upper faces */
        for (int a = 0; a < 3; a++) {
            double f = ((double)p[a] - origin[a]) / h;
            c[a] = (int64_t)floor(f);
            lo_gap[a] = (f - (double)c[a]) * h;
            hi_gap[a] = h - lo_gap[a];
            double m = lo_gap[a] < hi_gap[a] ? lo_gap[a] : hi_gap[a];
            if (m < margin) margin = m;
        }
        float best = INFINITY;
        int done = 0;
        for (int64_t k = 0; k <= 4 && !done; k++) {
            for (int64_t dx = -k; dx <= k; dx++)
                for (int64_t dy = -k; dy <= k; dy++) {
                    int edge = (dx == -k || dx == k || dy == -k || dy == k);
                    for (int64_t dz = -k; dz <= k; dz += (edge || k == 0) ? 1 : 2 * k) {
                        /* a cube no nearer than the best point so far cannot hold a nearer one */
                        int64_t d[3] = {dx, dy, dz};
                        double lb = 0;
                        for (int a = 0; a < 3; a++) {
                            double g = d[a] > 0 ? (double)(d[a] - 1) * h + hi_gap[a]
                                                : (d[a] < 0 ? (double)(-d[a] - 1) * h + lo_gap[a] : 0);
                            lb += g * g;
                        }
                        if (lb > (double)best * (1 + 1e-5)) continue;
                        uint64_t x = (uint64_t)(c[0] + dx), y = (uint64_t)(c[1] + dy), z = (uint64_t)(c[2] + dz);
                        if (x >= dim[0] || y >= dim[1] || z >= dim[2]) continue; /* negative wraps to huge */
                        uint64_t want = nn_key(x, y, z, dim);
                        uint64_t s = nn_slot(want, mask);
                        while (tab[s] >= 0 && key[tab[s]] != want) s = (s + 1) & mask;
                        if (tab[s] < 0) continue;
                        const float *e = sorted + 3 * start[tab[s] + 1];
                        for (const float *o = sorted + 3 * start[tab[s]]; o < e; o += 3) {
                            float ex = p[0] - o[0], ey = p[1] - o[1], ez = p[2] - o[2];
                            float v = (ex * ex + ey * ey) + ez * ez;
                            if (v < best) best = v;
                        }
                    }
                }
            double bound = (double)k * h + margin;
            if (bound > radius || (double)best * (1 + 1e-5) <= bound * bound) done = 1;
            else if (k >= 1 && best == INFINITY) break;
        }
        d2[i] = best;
        far[i] = !done;
    }
}

/* Free the work arrays kept for reuse (big_alloc.h); called when an evaluation ends. */
void scan_release(void) { big_release(); }
