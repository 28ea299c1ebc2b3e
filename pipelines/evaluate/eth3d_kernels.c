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
    int32_t *key = malloc((size_t)(n + 1) * sizeof(int32_t));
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
    int64_t *fill = malloc((size_t)ncell * sizeof(int64_t));
    if (!fill) {
        free(key);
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
    free(fill);
    free(key);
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
