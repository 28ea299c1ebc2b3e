/* GoConv3D CPU kernels: the GCP gather (index + depth lerp) and the aggregation conv's epilogue.
 *
 * The matrix multiply between them stays in torch (MKL / oneDNN AMX); these two loops are what
 * torch could only express as ~15 separate elementwise passes over the 9x tensor.
 *
 * Layouts (all contiguous, one batch element per call, rows r0..r1 of the output):
 *   x      pixel-major volume [h, w, D, C]            float32 or bfloat16 (uint16 bits)
 *   centre [ho, wo, D]   hypothesis k at the output pixel (float32)
 *   ratio, h0, h1 [ho, wo, 9]   rho_j and neighbour j's first two hypotheses (float32)
 *   g      gathered band [(r1-r0)*wo*D, 9*C], row (pixel, k), column j*C + c
 *   y      band GEMM result [(r1-r0)*wo*D, 3*Co], column t*Co + o (depth tap t reads hypothesis k+t-1)
 *
 * nthreads: OpenMP threads inside the call (1 when the caller runs bands on its own workers).
 *
 * Arithmetic follows gcp.index_taps_ / gcp_fast._band operation by operation (compiled with
 * -ffp-contract=off, so no FMA changes a rounding): the GCP index divides by the tiny hypothesis
 * step, which amplifies any rounding, and the lerp is torch.lerp's two-sided formula.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

static inline float bf16_to_f32(uint16_t v) {
    uint32_t u = (uint32_t)v << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline uint16_t f32_to_bf16(float f) {  /* round to nearest even, as torch */
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40);  /* NaN stays NaN */
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

static inline int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* The GCP index of one propagated hypothesis (gcp.index_taps_): floor tap and fraction. */
static inline float gcp_index(float rho, float hc, float a0, float a1, int inverse, int d, int *tap) {
    float idx = rho * hc;
    if (inverse) {
        float i0 = 1.0f / a0;
        idx = (1.0f / idx - i0) / (1.0f / a1 - i0);
    } else {
        idx = (idx - a0) / (a1 - a0);
    }
    if (isnan(idx)) idx = -1.0f;
    if (idx < -1.0f) idx = -1.0f;       /* also -inf */
    if (idx > (float)d) idx = (float)d; /* also +inf */
    float f = floorf(idx);
    *tap = (int)f;
    return idx - f;
}

/* g[row, j*C + c] = lerp(x[q_j, f, c], x[q_j, f+1, c], frac), taps outside [0, D) read zero. */
void gcp_gather(const void *x, int x_bf16, int h, int w, int d, int c,
                const float *centre, const float *ratio, const float *h0, const float *h1,
                int wo, int stride, int inverse, int r0, int r1, void *g, int g_bf16, int nthreads) {
    const long npix = (long)(r1 - r0) * wo;
    const long row_len = 9L * c;
#pragma omp parallel if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    {
        float zero[256], a[256], b[256], out[256];  /* C <= 256 (checked by the caller) */
        memset(zero, 0, sizeof zero);
#pragma omp for schedule(dynamic, 16)
        for (long p = 0; p < npix; p++) {
            const int r = r0 + (int)(p / wo), col = (int)(p % wo);
            const long po = (long)r * wo + col;  /* output pixel in the geometry arrays */
            const float *hc = centre + po * d;
            for (int j = 0; j < 9; j++) {
                const int qy = clampi(r * stride + j / 3 - 1, 0, h - 1);
                const int qx = clampi(col * stride + j % 3 - 1, 0, w - 1);
                const long qbase = ((long)qy * w + qx) * d;  /* first depth row of neighbour q */
                const float rho = ratio[po * 9 + j], a0 = h0[po * 9 + j], a1 = h1[po * 9 + j];
                for (int k = 0; k < d; k++) {
                    int f;
                    const float t = gcp_index(rho, hc[k], a0, a1, inverse, d, &f);
                    const float *va = zero, *vb = zero;
                    if (x_bf16) {
                        const uint16_t *xs = (const uint16_t *)x;
                        if (f >= 0 && f < d) {
                            for (int i = 0; i < c; i++) a[i] = bf16_to_f32(xs[(qbase + f) * c + i]);
                            va = a;
                        }
                        if (f + 1 >= 0 && f + 1 < d) {
                            for (int i = 0; i < c; i++) b[i] = bf16_to_f32(xs[(qbase + f + 1) * c + i]);
                            vb = b;
                        }
                    } else {
                        const float *xs = (const float *)x;
                        if (f >= 0 && f < d) va = xs + (qbase + f) * c;
                        if (f + 1 >= 0 && f + 1 < d) vb = xs + (qbase + f + 1) * c;
                    }
                    const long o = (p * d + k) * row_len + (long)j * c;
                    float *dst = g_bf16 ? out : (float *)g + o;
                    /* torch.lerp: start + t * (end - start) for |t| < 0.5, else end - (end - start) * (1 - t) */
                    if (t < 0.5f) {
                        for (int i = 0; i < c; i++) dst[i] = va[i] + t * (vb[i] - va[i]);
                    } else {
                        const float u = 1.0f - t;
                        for (int i = 0; i < c; i++) dst[i] = vb[i] - (vb[i] - va[i]) * u;
                    }
                    if (g_bf16) {
                        uint16_t *gs = (uint16_t *)g + o;
                        for (int i = 0; i < c; i++) gs[i] = f32_to_bf16(out[i]);
                    }
                }
            }
        }
    }
}

/* Depth taps, BN affine, ReLU, pixel shuffle and skip addition of one band of the layer output.
 *
 * v[pixel, k, o] = (y[k, 1, o] + y[k-1, 0, o]) + y[k+1, 2, o] (zero outside [0, D)), then
 * v * scale[o] + shift[o] (if scale), relu (if relu). Without shuffle it goes to out[pixel, k, o]
 * (out [ho, wo, D, Co], band rows r0..r1); with shuffle, o = c*4 + ry*2 + rx goes to
 * out[2*row + ry, 2*col + rx, k, c] (out [2ho, 2wo, D, Co/4]). res (same layout as out, or NULL) is
 * added last (the U-Net's skip connections come after the ReLU).
 */
void gcp_epilogue(const void *y, int y_bf16, int wo, int d, int co, int r0, int r1,
                  const float *scale, const float *shift, int relu, int shuffle,
                  const void *res, void *out, int out_bf16, int nthreads) {
    const long npix = (long)(r1 - r0) * wo;
    const int cs = shuffle ? co / 4 : co;
#pragma omp parallel if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    {
        float v[1024], t[1024];  /* Co <= 1024 (checked by the caller) */
#pragma omp for schedule(dynamic, 16)
        for (long p = 0; p < npix; p++) {
            const int r = r0 + (int)(p / wo), col = (int)(p % wo);
            for (int k = 0; k < d; k++) {
                const long yrow = (p * d + k) * 3L * co;
                for (int o = 0; o < co; o++) {
                    float s;
                    if (y_bf16) {
                        const uint16_t *ys = (const uint16_t *)y;
                        s = bf16_to_f32(ys[yrow + co + o]);
                        if (k > 0) s = s + bf16_to_f32(ys[yrow - 3L * co + o]);
                        if (k < d - 1) s = s + bf16_to_f32(ys[yrow + 3L * co + 2 * co + o]);
                    } else {
                        const float *ys = (const float *)y;
                        s = ys[yrow + co + o];
                        if (k > 0) s = s + ys[yrow - 3L * co + o];
                        if (k < d - 1) s = s + ys[yrow + 3L * co + 2 * co + o];
                    }
                    t[o] = s;  /* float32 from here on, also for bf16 GEMM results */
                }
                for (int o = 0; o < co; o++) {
                    float s = t[o];
                    if (scale) {
                        s = s * scale[o];
                        s = s + shift[o];
                    }
                    if (relu && s < 0.0f) s = 0.0f;
                    v[o] = s;
                }
                for (int o = 0; o < co; o++) {
                    long dst;
                    if (shuffle) {
                        const int c = o / 4, ry = (o / 2) % 2, rx = o % 2;
                        dst = (((long)(2 * r + ry) * (2 * wo) + 2 * col + rx) * d + k) * cs + c;
                    } else {
                        dst = (((long)r * wo + col) * d + k) * cs + o;
                    }
                    float s = v[o];
                    if (res) s = s + (out_bf16 ? bf16_to_f32(((const uint16_t *)res)[dst]) : ((const float *)res)[dst]);
                    if (out_bf16) ((uint16_t *)out)[dst] = f32_to_bf16(s);
                    else ((float *)out)[dst] = s;
                }
            }
        }
    }
}
