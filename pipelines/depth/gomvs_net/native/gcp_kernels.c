/* GoConv3D CPU kernels: the GCP gather (index + depth lerp) and the aggregation conv's epilogue.
 *
 * The matrix multiply between them stays in torch (MKL / oneDNN AMX); these two loops are what
 * torch could only express as ~15 separate elementwise passes over the 9x tensor.
 *
 * Layouts (all contiguous, one batch element per call, rows r0..r1 of the output):
 *   x      pixel-major volume [h, w, D, C]            float32 or bfloat16 (uint16 bits)
 *   hyp    [D, h, w] per-pixel hypotheses, normal [3, h, w] (float32, the layer's input resolution)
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
#if defined(__AVX2__)
#include <immintrin.h>
#endif
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <omp.h>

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

/* dst[0:n] = bf16(src[0:n]), round to nearest even. With AVX512-BF16 the conversion instruction
 * (8 per op, 256-bit like the rest of the loop; it treats denormals as zero, which activations
 * of this size never are), else the scalar form above. */
static inline void f32_to_bf16_row(uint16_t *dst, const float *src, int n) {
    int i = 0;
#if defined(__AVX512BF16__) && defined(__AVX512VL__)
    for (; i + 8 <= n; i += 8) {
        const __m128bh v = _mm256_cvtneps_pbh(_mm256_loadu_ps(src + i));
        memcpy(dst + i, &v, 16);
    }
#endif
    for (; i < n; i++) dst[i] = f32_to_bf16(src[i]);
}

static inline int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* The GCP indices of one neighbour for all D centre hypotheses (gcp.index_taps_): floor tap and
 * fraction. Separate loops per mode with no early exit, so the compiler vectorises them over k
 * (same IEEE operations per element, hence the same roundings as the scalar form). */
static void gcp_index_row(float rho, const float *hc, float a0, float a1, int inverse, int d, int *tap,
                          float *frac) {
    const float lim = (float)d;
    if (inverse) {
        const float i0 = 1.0f / a0, den = 1.0f / a1 - i0;
        for (int k = 0; k < d; k++) {
            float idx = (1.0f / (rho * hc[k]) - i0) / den;
            idx = isnan(idx) ? -1.0f : idx;
            idx = idx < -1.0f ? -1.0f : idx; /* also -inf */
            idx = idx > lim ? lim : idx;     /* also +inf */
            const float f = floorf(idx);
            tap[k] = (int)f;
            frac[k] = idx - f;
        }
    } else {
        const float den = a1 - a0;
        for (int k = 0; k < d; k++) {
            float idx = (rho * hc[k] - a0) / den;
            idx = isnan(idx) ? -1.0f : idx;
            idx = idx < -1.0f ? -1.0f : idx;
            idx = idx > lim ? lim : idx;
            const float f = floorf(idx);
            tap[k] = (int)f;
            frac[k] = idx - f;
        }
    }
}

/* rho_j of gcp.depth_ratio for a centre at normalised image coordinates (uc, vc) and its neighbour q
 * at (uq, vq) (u = (x - cx) / fx, v = (y - cy) / fy, precomputed per column and row: the same
 * divisions the per-pixel form did, done once), same operation order. */
static inline float depth_ratio(const float *normal, long hw, long q, float uc, float vc, float uq, float vq) {
    const float n0 = normal[q], n1 = normal[hw + q], n2 = normal[2 * hw + q];
    const float num = (n0 * uc + n1 * vc) + n2;
    float den = (n0 * uq + n1 * vq) + n2;
    if (fabsf(den) < 1e-8f) den = den > 0.0f ? 1e-8f : (den < 0.0f ? -1e-8f : 0.0f);
    const float r = num / den;
    return isfinite(r) ? r : 1.0f;  /* fronto-parallel fallback */
}

/* y[0:n] = row[0:k] @ w[k, n16] (w row-major, n16 = n rounded up to 16 with zero columns), float32.
 * Two forms, both vectorised with register accumulators: n >= 8 adds rows of w into 16-wide blocks
 * of y; small n takes dot products with wt = w^T [n, k] in 16 partial sums. Summation order differs
 * from the GEMM's only by rounding (~1e-7 relative). */
static inline void small_matvec(const float *row, int k, const float *w, const float *wt, int n, float *y) {
    if (n >= 8) {
        const int n16 = (n + 15) & ~15;
        for (int o0 = 0; o0 < n; o0 += 16) {
            const int m = n - o0 < 16 ? n - o0 : 16;
#if defined(__AVX512F__)
            /* The loop below in one register: gcc kept its 16 sums in scalar registers (16 scalar
             * mul + add per input); mul then add, no FMA, so every lane rounds as before. */
            __m512 acc = _mm512_setzero_ps();
            for (int i = 0; i < k; i++)
                acc = _mm512_add_ps(acc, _mm512_mul_ps(_mm512_set1_ps(row[i]), _mm512_loadu_ps(w + (long)i * n16 + o0)));
            _mm512_mask_storeu_ps(y + o0, (__mmask16)((1u << m) - 1u), acc);
#elif defined(__AVX2__)
            /* The same in two 8-wide registers (AVX2 CPUs; gcc left the form below scalar there too). */
            __m256 acc0 = _mm256_setzero_ps(), acc1 = _mm256_setzero_ps();
            for (int i = 0; i < k; i++) {
                const __m256 v = _mm256_set1_ps(row[i]);
                const float *wr = w + (long)i * n16 + o0;
                acc0 = _mm256_add_ps(acc0, _mm256_mul_ps(v, _mm256_loadu_ps(wr)));
                acc1 = _mm256_add_ps(acc1, _mm256_mul_ps(v, _mm256_loadu_ps(wr + 8)));
            }
            float acc[16];
            _mm256_storeu_ps(acc, acc0);
            _mm256_storeu_ps(acc + 8, acc1);
            for (int l = 0; l < m; l++) y[o0 + l] = acc[l];
#else
            float acc[16] = {0};
            for (int i = 0; i < k; i++) {
                const float v = row[i];
                const float *wr = w + (long)i * n16 + o0;
                for (int l = 0; l < 16; l++) acc[l] = acc[l] + v * wr[l];
            }
            for (int l = 0; l < m; l++) y[o0 + l] = acc[l];
#endif
        }
        return;
    }
    for (int o = 0; o < n; o++) {
        const float *wr = wt + (long)o * k;
        float acc[16] = {0};
        int i = 0;
        for (; i + 16 <= k; i += 16)
            for (int l = 0; l < 16; l++) acc[l] = acc[l] + row[i + l] * wr[i + l];
        float s = 0.0f;
        for (; i < k; i++) s = s + row[i] * wr[i];
        for (int l = 0; l < 16; l++) s = s + acc[l];
        y[o] = s;
    }
}

#if defined(__AVX2__)
/* dst[i * 8 + l] = src[l * stride + i], i, l < 8: an 8x8 transpose in registers (moves only). */
static inline void transpose8x8(const float *src, long stride, float *dst) {
    __m256 r[8], t[8], u[8];
    for (int l = 0; l < 8; l++) r[l] = _mm256_loadu_ps(src + l * stride);
    for (int l = 0; l < 8; l += 2) {
        t[l] = _mm256_unpacklo_ps(r[l], r[l + 1]);     /* a0 b0 a1 b1 | a4 b4 a5 b5 */
        t[l + 1] = _mm256_unpackhi_ps(r[l], r[l + 1]); /* a2 b2 a3 b3 | a6 b6 a7 b7 */
    }
    for (int l = 0; l < 8; l += 4) {
        u[l] = _mm256_shuffle_ps(t[l], t[l + 2], _MM_SHUFFLE(1, 0, 1, 0));     /* column 0 | 4 of 4 rows */
        u[l + 1] = _mm256_shuffle_ps(t[l], t[l + 2], _MM_SHUFFLE(3, 2, 3, 2)); /* column 1 | 5 */
        u[l + 2] = _mm256_shuffle_ps(t[l + 1], t[l + 3], _MM_SHUFFLE(1, 0, 1, 0)); /* column 2 | 6 */
        u[l + 3] = _mm256_shuffle_ps(t[l + 1], t[l + 3], _MM_SHUFFLE(3, 2, 3, 2)); /* column 3 | 7 */
    }
    for (int i = 0; i < 4; i++) {
        _mm256_storeu_ps(dst + i * 8, _mm256_permute2f128_ps(u[i], u[i + 4], 0x20));
        _mm256_storeu_ps(dst + (i + 4) * 8, _mm256_permute2f128_ps(u[i], u[i + 4], 0x31));
    }
}
#endif

/* small_matvec for rows rows of rows_k (k values each, row-major), y [rows, n], in the same
 * operations per row. For n < 8 each dot product ends in a chain of ~k/16 + 16 dependent scalar
 * adds (latency-bound); here 8 rows run side by side, one per vector lane, each lane adding in
 * the scalar form's order, so every result is bit-identical to small_matvec's. */
static void small_matvec_rows(const float *rows_k, int rows, int k, const float *w, const float *wt, int n,
                              float *y) {
    int r = 0;
#if defined(__AVX2__) && !defined(__AVX512F__)
    if (n >= 8 && n <= 32) {
        /* small_matvec's n >= 8 form two rows at a time in ceil(n / 8) registers each (the 16-wide
         * blocks computed 32 columns for the first layer's 24): more independent sums in flight,
         * each lane adding in the same order, so the same bits. */
        const int n16 = (n + 15) & ~15, nv = (n + 7) / 8;
        for (; r + 2 <= rows; r += 2) {
            const float *x0 = rows_k + (long)r * k, *x1 = x0 + k;
            __m256 a0[4], a1[4];
            for (int v = 0; v < 4; v++) a0[v] = a1[v] = _mm256_setzero_ps();
            for (int i = 0; i < k; i++) {
                const __m256 b0 = _mm256_set1_ps(x0[i]), b1 = _mm256_set1_ps(x1[i]);
                const float *wr = w + (long)i * n16;
                for (int v = 0; v < nv; v++) {
                    const __m256 wv = _mm256_loadu_ps(wr + 8 * v);
                    a0[v] = _mm256_add_ps(a0[v], _mm256_mul_ps(b0, wv));
                    a1[v] = _mm256_add_ps(a1[v], _mm256_mul_ps(b1, wv));
                }
            }
            float t0[32], t1[32];
            for (int v = 0; v < nv; v++) {
                _mm256_storeu_ps(t0 + 8 * v, a0[v]);
                _mm256_storeu_ps(t1 + 8 * v, a1[v]);
            }
            memcpy(y + (long)r * n, t0, sizeof(float) * n);
            memcpy(y + (long)(r + 1) * n, t1, sizeof(float) * n);
        }
    }
#endif
#if defined(__AVX2__)
    if (n < 8 && k <= 8192 / 8) {
        float t[8192];  /* [k, 8]: element i of the 8 rows side by side */
        for (; r + 8 <= rows; r += 8) {
            int i0 = 0;
            for (; i0 + 8 <= k; i0 += 8) transpose8x8(rows_k + (long)r * k + i0, k, t + i0 * 8);
            for (int l = 0; l < 8; l++)
                for (int i = i0; i < k; i++) t[i * 8 + l] = rows_k[(long)(r + l) * k + i];
            for (int o = 0; o < n; o++) {
                const float *wr = wt + (long)o * k;
                __m256 acc[16];
                for (int l = 0; l < 16; l++) acc[l] = _mm256_setzero_ps();
                int i = 0;
                for (; i + 16 <= k; i += 16)
                    for (int l = 0; l < 16; l++)
                        acc[l] = _mm256_add_ps(acc[l], _mm256_mul_ps(_mm256_loadu_ps(t + (i + l) * 8),
                                                                     _mm256_set1_ps(wr[i + l])));
                __m256 s = _mm256_setzero_ps();
                for (; i < k; i++) s = _mm256_add_ps(s, _mm256_mul_ps(_mm256_loadu_ps(t + i * 8), _mm256_set1_ps(wr[i])));
                for (int l = 0; l < 16; l++) s = _mm256_add_ps(s, acc[l]);
                float out[8];
                _mm256_storeu_ps(out, s);
                for (int l = 0; l < 8; l++) y[(long)(r + l) * n + o] = out[l];
            }
        }
    }
#endif
    for (; r < rows; r++) small_matvec(rows_k + (long)r * k, k, w, wt, n, y + (long)r * n);
}

static inline __attribute__((always_inline)) void lerp_row(float *restrict dst, const float *base, const float *va,
                                                          const float *vb, float coef, int c) {
    for (int i = 0; i < c; i++) dst[i] = base[i] + coef * (vb[i] - va[i]);
}

/* Depth taps, BN affine, ReLU, pixel shuffle and skip addition of one band of the layer output.
 *
 * v[pixel, k, o] = (y[k, 1, o] + y[k-1, 0, o]) + y[k+1, 2, o] (zero outside [0, D)), then
 * v * scale[o] + shift[o] (if scale), relu (if relu). Without shuffle it goes to out[pixel, k, o]
 * (out [ho, wo, D, Co], band rows r0..r1); with shuffle, o = c*4 + ry*2 + rx goes to
 * out[2*row + ry, 2*col + rx, k, c] (out [2ho, 2wo, D, Co/4]). res (same layout as out, or NULL) is
 * added last (the U-Net's skip connections come after the ReLU).
 */
/* Row o of y (bf16 or float32) as float32 into dst; vectorises (bf16: a 16-bit shift). */
static inline const float *y_row(const void *y, int y_bf16, long off, int n, float *dst) {
    if (!y_bf16) return (const float *)y + off;
    const uint16_t *ys = (const uint16_t *)y + off;
    for (int o = 0; o < n; o++) dst[o] = bf16_to_f32(ys[o]);
    return dst;
}

/* The epilogue of one output pixel (row r, column col): ypix its D rows of y [D, 3*Co]. */
static inline void epilogue_pixel(const void *ypix, int y_bf16, int r, int col, int wo, int d, int co,
                                  const float *scale, const float *shift, int relu, int shuffle,
                                  const void *res, void *out, int out_bf16) {
    const void *y = ypix;
    const int cs = shuffle ? co / 4 : co;
    float v[1024], b0[1024], b1[1024], b2[1024];  /* Co <= 1024 (checked by the caller) */
    for (int k = 0; k < d; k++) {
        const long yrow = ((long)k * 3) * co;
        /* (y[k, 1] + y[k-1, 0]) + y[k+1, 2], the terms outside [0, D) left out: the same
         * additions in the same order as before, with the edge tests out of the loop. */
        const float *m = y_row(y, y_bf16, yrow + co, co, b1);
        if (k > 0 && k < d - 1) {
            const float *l = y_row(y, y_bf16, yrow - 3L * co, co, b0);
            const float *u = y_row(y, y_bf16, yrow + 3L * co + 2 * co, co, b2);
            for (int o = 0; o < co; o++) v[o] = (m[o] + l[o]) + u[o];
        } else if (k > 0) {
            const float *l = y_row(y, y_bf16, yrow - 3L * co, co, b0);
            for (int o = 0; o < co; o++) v[o] = m[o] + l[o];
        } else if (k < d - 1) {
            const float *u = y_row(y, y_bf16, yrow + 3L * co + 2 * co, co, b2);
            for (int o = 0; o < co; o++) v[o] = m[o] + u[o];
        } else {
            for (int o = 0; o < co; o++) v[o] = m[o];
        }
        if (scale)
            for (int o = 0; o < co; o++) v[o] = v[o] * scale[o] + shift[o];
        if (relu)
            for (int o = 0; o < co; o++) v[o] = v[o] < 0.0f ? 0.0f : v[o];
        /* Output channel c of shuffle position (ry, rx) is pre-shuffle channel c*4 + ry*2 + rx. */
        for (int q = 0; q < (shuffle ? 4 : 1); q++) {
            const int ry = q >> 1, rx = q & 1;
            const long dst = shuffle ? (((long)(2 * r + ry) * (2 * wo) + 2 * col + rx) * d + k) * cs
                                     : (((long)r * wo + col) * d + k) * cs;
            const int step = shuffle ? 4 : 1;
            const float *vs = v + q;
            if (out_bf16) {
                uint16_t *os = (uint16_t *)out + dst;
                const uint16_t *rs = res ? (const uint16_t *)res + dst : 0;
                for (int c = 0; c < cs; c++)
                    os[c] = f32_to_bf16(rs ? vs[c * step] + bf16_to_f32(rs[c]) : vs[c * step]);
            } else {
                float *os = (float *)out + dst;
                if (res) {
                    const float *rs = (const float *)res + dst;
                    for (int c = 0; c < cs; c++) os[c] = vs[c * step] + rs[c];
                } else {
                    for (int c = 0; c < cs; c++) os[c] = vs[c * step];
                }
            }
        }
    }}

/* g[row, j*C + c] = lerp(x[q_j, f, c], x[q_j, f+1, c], frac), taps outside [0, D) read zero.
 * hyp [D, h, w] and normal [3, h, w] (float32) at the input resolution, K's fx, fy, cx, cy there.
 *
 * Direct mode (wd != NULL, float32 g): for layers whose GEMM is too thin for a BLAS to run well
 * (C = 1: K = 9; one output channel: N = 3), the pixel's D gathered rows stay in a local buffer and
 * g receives y[row, 0:nd] = row @ wd[9C, nd] (wdt = wd^T) instead, so no 9C-wide band is written
 * or read again. Needs D*9*C <= 8192.
 *
 * Fused epilogue (direct mode and eout != NULL): each pixel's D rows of y stay in a local buffer too
 * and go straight through epilogue_pixel (scale .. res as gcp_epilogue's, float32 eout), so y is
 * never written; g is unused. */
/* gcp_gather over output pixels p0..p1 (row-major in [ho, wo]; g's rows start at pixel p0). */
static void gather_pixels(const void *x, int x_bf16, int h, int w, int d, int c, const float *hyp,
                          const float *normal, float fx, float fy, float cx, float cy, int wo, int stride,
                          int inverse, long p0, long p1, void *g, int g_bf16, int nthreads, const float *wd,
                          const float *wdt, int nd, const float *scale, const float *shift, int relu, int shuffle,
                          const void *res, void *eout) {
    const long npix = p1 - p0;
    const long row_len = 9L * c, hw = (long)h * w;
#pragma omp parallel if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    {
        /* C <= 256, D <= 1024 (checked by the caller) */
        float zero[256], a[256], b[256], out[1024], hc[1024], frac[1024], local[8192];
        int tap[1024];
        memset(zero, 0, sizeof zero);
        /* u of every column, v of every row (the ratio's divisions, once per layer and thread) */
        float *uv = malloc(sizeof(float) * (size_t)(w + h));
        for (int i = 0; i < w; i++) uv[i] = ((float)i - cx) / fx;
        for (int i = 0; i < h; i++) uv[w + i] = ((float)i - cy) / fy;
        float *ybuf = wd && eout ? malloc(sizeof(float) * (size_t)d * nd) : NULL;
#pragma omp for schedule(dynamic, 16)
        for (long p = 0; p < npix; p++) {
            const int r = (int)((p0 + p) / wo), col = (int)((p0 + p) % wo);
            const int cy0 = r * stride, cx0 = col * stride;  /* the window centre, always inside */
            for (int k = 0; k < d; k++) hc[k] = hyp[k * hw + (long)cy0 * w + cx0];
            for (int j = 0; j < 9; j++) {
                const int qy = clampi(cy0 + j / 3 - 1, 0, h - 1);
                const int qx = clampi(cx0 + j % 3 - 1, 0, w - 1);
                const long qbase = ((long)qy * w + qx) * d;  /* first depth row of neighbour q */
                const float rho = depth_ratio(normal, hw, (long)qy * w + qx, uv[cx0], uv[w + cy0], uv[qx], uv[w + qy]);
                const float a0 = hyp[(long)qy * w + qx], a1 = hyp[hw + (long)qy * w + qx];
                gcp_index_row(rho, hc, a0, a1, inverse, d, tap, frac);
                if (c == 1 && !x_bf16) {
                    /* One channel (the U-Net's first layer reads the cost volume): the same lerp as
                     * below, branch-free over k so it vectorises (masked loads for the zero taps). */
                    const float *xs = (const float *)x + qbase;
                    for (int k = 0; k < d; k++) {
                        const int f = tap[k];
                        const float t = frac[k];
                        const float va = (f >= 0 && f < d) ? xs[f] : 0.0f;
                        const float vb = (f + 1 >= 0 && f + 1 < d) ? xs[f + 1] : 0.0f;
                        const int lo = t < 0.5f;
                        out[k] = (lo ? va : vb) + (lo ? t : -(1.0f - t)) * (vb - va);
                    }
                    if (wd) {
                        for (int k = 0; k < d; k++) local[k * 9 + j] = out[k];
                    } else if (g_bf16) {
                        for (int k = 0; k < d; k++) ((uint16_t *)g)[(p * d + k) * 9 + j] = f32_to_bf16(out[k]);
                    } else {
                        for (int k = 0; k < d; k++) ((float *)g)[(p * d + k) * 9 + j] = out[k];
                    }
                    continue;
                }
#if defined(__AVX512F__) && defined(__AVX512VL__)
                if (c % 8 == 0 && !x_bf16) {
                    /* float32 rows of 8k channels: the loop below with the zero taps as masked loads
                     * and the (base, coef) choice as a select, so no branch depends on the data (the
                     * taps at the ends of the range are frequent); the same operations per element,
                     * so the same bits. */
                    const float *xs = (const float *)x + qbase * c;
                    for (int k = 0; k < d; k++) {
                        const int f = tap[k];
                        const float t = frac[k];
                        const __mmask8 ma = (unsigned)f < (unsigned)d ? 0xFF : 0, mb = (unsigned)(f + 1) < (unsigned)d ? 0xFF : 0;
                        const float *ra = xs + (long)f * c, *rb = ra + c;  /* masked off where outside: not read */
                        const int lo = t < 0.5f;
                        const __m256 coef = _mm256_set1_ps(lo ? t : -(1.0f - t));
                        const long o = (p * d + k) * row_len + (long)j * c;
                        float *dst = wd ? local + (long)k * row_len + (long)j * c : (g_bf16 ? out : (float *)g + o);
                        for (int i = 0; i < c; i += 8) {
                            const __m256 va = _mm256_maskz_loadu_ps(ma, ra + i), vb = _mm256_maskz_loadu_ps(mb, rb + i);
                            const __m256 base = lo ? va : vb;
                            _mm256_storeu_ps(dst + i, _mm256_add_ps(base, _mm256_mul_ps(coef, _mm256_sub_ps(vb, va))));
                        }
                        if (g_bf16 && !wd) f32_to_bf16_row((uint16_t *)g + o, out, c);
                    }
                    continue;
                }
#elif defined(__AVX2__)
                if (c % 8 == 0 && !x_bf16) {
                    /* The masked form above on AVX2: a tap outside the column reads the zero row and
                     * the base row is chosen by pointer (selects, no branch on the data); the same
                     * operations per element, so the same bits. */
                    const float *xs = (const float *)x + qbase * c;
                    for (int k = 0; k < d; k++) {
                        const int f = tap[k];
                        const float t = frac[k];
                        const float *ra = (unsigned)f < (unsigned)d ? xs + (long)f * c : zero;
                        const float *rb = (unsigned)(f + 1) < (unsigned)d ? xs + (long)(f + 1) * c : zero;
                        const int lo = t < 0.5f;
                        const float *rs = lo ? ra : rb;
                        const __m256 coef = _mm256_set1_ps(lo ? t : -(1.0f - t));
                        const long o = (p * d + k) * row_len + (long)j * c;
                        float *dst = wd ? local + (long)k * row_len + (long)j * c : (g_bf16 ? out : (float *)g + o);
                        for (int i = 0; i < c; i += 8) {
                            const __m256 va = _mm256_loadu_ps(ra + i), vb = _mm256_loadu_ps(rb + i);
                            _mm256_storeu_ps(dst + i, _mm256_add_ps(_mm256_loadu_ps(rs + i),
                                                                    _mm256_mul_ps(coef, _mm256_sub_ps(vb, va))));
                        }
                        if (g_bf16 && !wd) f32_to_bf16_row((uint16_t *)g + o, out, c);
                    }
                    continue;
                }
#endif
                for (int k = 0; k < d; k++) {
                    const int f = tap[k];
                    const float t = frac[k];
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
                    float *dst = wd ? local + (long)k * row_len + (long)j * c : (g_bf16 ? out : (float *)g + o);
                    /* torch.lerp: start + t * (end - start) for |t| < 0.5, else end - (end - start) * (1 - t),
                     * written as one branch-free form base + coef * (end - start) with (base, coef) =
                     * (start, t) or (end, -(1 - t)): negating a factor and adding the negation are exact,
                     * so the bits are torch's (the branch on t was a coin flip per sample). */
                    const int lo = t < 0.5f;
                    const float *base = lo ? va : vb;
                    const float coef = lo ? t : -(1.0f - t);
                    switch (c) {  /* the U-Net's channel counts as constants: unrolled vector code */
                        case 8: lerp_row(dst, base, va, vb, coef, 8); break;
                        case 16: lerp_row(dst, base, va, vb, coef, 16); break;
                        case 32: lerp_row(dst, base, va, vb, coef, 32); break;
                        case 64: lerp_row(dst, base, va, vb, coef, 64); break;
                        default: lerp_row(dst, base, va, vb, coef, c);
                    }
                    if (g_bf16 && !wd) f32_to_bf16_row((uint16_t *)g + o, out, c);
                }
            }
            if (ybuf) {
                small_matvec_rows(local, d, (int)row_len, wd, wdt, nd, ybuf);
                epilogue_pixel(ybuf, 0, r, col, wo, d, nd / 3, scale, shift, relu, shuffle, res, eout, 0);
            } else if (wd) {
                small_matvec_rows(local, d, (int)row_len, wd, wdt, nd, (float *)g + p * d * nd);
            }
        }
        free(ybuf);
        free(uv);
    }
}

void gcp_gather(const void *x, int x_bf16, int h, int w, int d, int c, const float *hyp, const float *normal,
                float fx, float fy, float cx, float cy, int wo, int stride, int inverse, int r0, int r1,
                void *g, int g_bf16, int nthreads, const float *wd, const float *wdt, int nd,
                const float *scale, const float *shift, int relu, int shuffle, const void *res, void *eout) {
    gather_pixels(x, x_bf16, h, w, d, c, hyp, normal, fx, fy, cx, cy, wo, stride, inverse, (long)r0 * wo,
                  (long)r1 * wo, g, g_bf16, nthreads, wd, wdt, nd, scale, shift, relu, shuffle, res, eout);
}

void gcp_epilogue(const void *y, int y_bf16, int wo, int d, int co, int r0, int r1,
                  const float *scale, const float *shift, int relu, int shuffle,
                  const void *res, void *out, int out_bf16, int nthreads) {
    const long npix = (long)(r1 - r0) * wo;
    const int esz = y_bf16 ? 2 : 4;
#pragma omp parallel for schedule(dynamic, 16) if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    for (long p = 0; p < npix; p++)
        epilogue_pixel((const char *)y + p * d * 3L * co * esz, y_bf16, r0 + (int)(p / wo), (int)(p % wo), wo, d, co,
                       scale, shift, relu, shuffle, res, out, out_bf16);
}

/* One whole float32 GoConv3D layer in one call: tasks (batch element, output pixels p0..p1, row-major
 * in [ho, wo]) taken one at a time from a shared counter (schedule(dynamic, 1)) by nthreads threads,
 * each running gather -> GEMM -> epilogue on its own buffers (gcp_fast._run_layer_c sizes the tasks).
 *
 * Why in C: in gcp_fast's Python band loop every band went back to Python between its three calls,
 * so the workers took turns on the GIL, and a band was whole output rows, so a GEMM's rows were
 * fixed by the layer's width. Here nothing waits for anything but the task counter and the layer's
 * end, and a task's GEMM has the row count at which the BLAS runs fastest for its shape.
 *
 * The GEMM is the BLAS's sgemm (sgemm_fn: torch's own, MKL; called as torch.mm calls it, one thread
 * per task; MKL gives each row the same bits whatever the row count): y[m, nd] = g[m, 9C] @ wm[9C, nd]
 * (column-major: y^T = wm^T g^T). Per batch element i: xs[i] (pixel-major [h, w, D, C]), geo[2i..]
 * = (hyp, normal), kv[4i..] = fx, fy, cx, cy, res[i] / outs[i] as gcp_epilogue's (res NULL: none).
 * tasks [ntasks, 3] = (i, p0, p1), at most maxpix pixels each. wd != NULL: direct mode (the gather
 * multiplies and runs the epilogue itself; wm, sgemm unused). spent (or NULL): per thread
 * [nthreads, 3] CPU seconds added in gather, GEMM and epilogue (the profile). */
typedef void (*sgemm_fn)(const char *, const char *, const int *, const int *, const int *, const float *,
                         const float *, const int *, const float *, const int *, const float *, float *,
                         const int *);

static inline double thread_seconds(void) {
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

void gcp_layer(const void *const *xs, int x_bf16, int h, int w, int d, int c, const float *const *geo,
               const float *kv, int wo, int stride, int inverse, const int *tasks, int ntasks, int maxpix,
               const float *wm, int nd, void *sgemm, const float *wd, const float *wdt, const float *scale,
               const float *shift, int relu, int shuffle, const void *const *res, void *const *outs,
               int nthreads, double *spent) {
    const sgemm_fn gemm = (sgemm_fn)sgemm;
    const int k9 = 9 * c, co = nd / 3;
#pragma omp parallel num_threads(nthreads > 1 ? nthreads : 1)
    {
        const long rows = (long)maxpix * d;
        float *g = wd ? NULL : malloc(sizeof(float) * (size_t)(rows * k9));
        float *y = wd ? NULL : malloc(sizeof(float) * (size_t)(rows * nd));
        double *sp = spent ? spent + 3L * omp_get_thread_num() : NULL;
#pragma omp for schedule(dynamic, 1)
        for (int t = 0; t < ntasks; t++) {
            const int i = tasks[3 * t];
            const long p0 = tasks[3 * t + 1], p1 = tasks[3 * t + 2];
            const float *k4 = kv + 4L * i;
            const void *ri = res ? res[i] : NULL;
            const double t0 = sp ? thread_seconds() : 0.0;
            if (wd) {
                gather_pixels(xs[i], x_bf16, h, w, d, c, geo[2 * i], geo[2 * i + 1], k4[0], k4[1], k4[2], k4[3],
                              wo, stride, inverse, p0, p1, NULL, 0, 1, wd, wdt, nd, scale, shift, relu, shuffle,
                              ri, outs[i]);
                if (sp) sp[0] += thread_seconds() - t0;
                continue;
            }
            gather_pixels(xs[i], x_bf16, h, w, d, c, geo[2 * i], geo[2 * i + 1], k4[0], k4[1], k4[2], k4[3], wo,
                          stride, inverse, p0, p1, g, 0, 1, NULL, NULL, 0, NULL, NULL, 0, 0, NULL, NULL);
            const double t1 = sp ? thread_seconds() : 0.0;
            const int m = (int)(p1 - p0) * d;
            const float one = 1.0f, zero = 0.0f;
            gemm("N", "N", &nd, &m, &k9, &one, wm, &nd, g, &k9, &zero, y, &nd);
            const double t2 = sp ? thread_seconds() : 0.0;
            for (long p = p0; p < p1; p++)
                epilogue_pixel(y + (p - p0) * d * 3L * co, 0, (int)(p / wo), (int)(p % wo), wo, d, co, scale, shift,
                               relu, shuffle, ri, outs[i], 0);
            if (sp) {
                const double t3 = thread_seconds();
                sp[0] += t1 - t0;
                sp[1] += t2 - t1;
                sp[2] += t3 - t2;
            }
        }
        free(g);
        free(y);
    }
}

/* Homography warping fused with the matching cost (model._homo_warp_similarity, _matching_cost), float32.
 *
 * sim_i[k, y, x] = mean_c(src_i(bilinear at the projection of pixel (x, y) at depth hyp[k, y, x]) * ref[y, x, c]),
 * with rot_xyz_i = R_i [x, y, 1] per pixel (computed by torch, [3, h*w]), p = rot_xyz_i * d + t_i, zero
 * padding, align_corners=True and points with z < 1e-6 sampling zero, as the official. srcs[i], ref are
 * pixel-major [h, w, C], float32, or bfloat16 when feat_bf16 (read as they are: no float32 copies of
 * the features, the same values); hyp [D, h, w]. The bilinear weights and their sum follow torch's CPU
 * grid_sample kernel, so the warped values are the ones the official computes; the warped volume
 * itself is never written.
 *
 * wgt == NULL: out holds the nsrc similarity volumes [nsrc, D, h, w]. Else wgt [nsrc, h, w] are the
 * view weights and out [D, h, w] receives the weighted mean of all sources in one pass, with
 * _matching_cost's operations in its order: (((s0 w0 + s1 w1) + s2 w2) + ...) / ((((w0 + w1) + w2) + ...) + 1e-5).
 *
 * Per row (k, y) and per block of 16 pixels: (1) the projection and bilinear weights, branch-free so
 * it vectorises over pixels (a corner outside the image reads a zero row with weight 0, adding the
 * same +0 the scalar form added); (2) per pixel the C products bilinear * ref, vectorised over
 * channels, into a tile; (3) the channel sum in its sequential order for 16 pixels at once. The
 * per-pixel sequential channel sum was a chain of dependent scalar adds that bounded the loop. */
#define WB 16
/* One feature value as float32: bf16 features (bf = 1, uint16 bits) are widened exactly, so every
 * product below is the one the float32 copy of the features gave. */
#define FEAT(P, I) (bf ? bf16_to_f32(((const uint16_t *)(P))[I]) : ((const float *)(P))[I])
#define FEAT_AT(BASE, OFF) ((const char *)(BASE) + (long)(OFF) * (bf ? 2 : 4))
#if defined(__AVX2__)
static inline __m256 feat8(const void *p, int i, const int bf) {
    if (bf)  /* 8 bf16 -> float32: the bits shifted into the upper half (exact) */
        return _mm256_castsi256_ps(_mm256_slli_epi32(
            _mm256_cvtepu16_epi32(_mm_loadu_si128((const __m128i *)((const uint16_t *)p + i))), 16));
    return _mm256_loadu_ps((const float *)p + i);
}
#endif
static inline __attribute__((always_inline)) void warp_row_block(
        const void *src, const void *ref, const int bf, int h, int w, int c, const float *rot_xyz,
        const float *trans, const float *dep, long hw, long y, int x0, int n, const void *zero, float *tile,
        float *sim) {
    const float sx = (float)(w - 1) / 2.0f, sy = (float)(h - 1) / 2.0f;  /* exact: (n - 1) / 2 */
    const float *rx = rot_xyz + y * w + x0, *ry = rot_xyz + hw + y * w + x0, *rz = rot_xyz + 2 * hw + y * w + x0;
    float wt[4][WB];
    int off[4][WB];
#if defined(__AVX512F__)
    {  /* the scalar loop below, 16 pixels per vector (same IEEE operations in the same order) */
        const __mmask16 m = n >= WB ? (__mmask16)0xFFFF : (__mmask16)((1u << n) - 1u);
        const __m512 one = _mm512_set1_ps(1.0f), vsx = _mm512_set1_ps(sx), vsy = _mm512_set1_ps(sy);
        const __m512 d = _mm512_maskz_loadu_ps(m, dep);
        const __m512 pz = _mm512_add_ps(_mm512_mul_ps(_mm512_maskz_loadu_ps(m, rz), d), _mm512_set1_ps(trans[2]));
        const __mmask16 behind = _mm512_cmp_ps_mask(pz, _mm512_set1_ps(1e-6f), _CMP_LT_OQ);
        const __m512 pzs = _mm512_mask_blend_ps(behind, pz, one);
        const __m512 px = _mm512_add_ps(_mm512_mul_ps(_mm512_maskz_loadu_ps(m, rx), d), _mm512_set1_ps(trans[0]));
        const __m512 py = _mm512_add_ps(_mm512_mul_ps(_mm512_maskz_loadu_ps(m, ry), d), _mm512_set1_ps(trans[1]));
        __m512 gx = _mm512_sub_ps(_mm512_div_ps(_mm512_div_ps(px, pzs), vsx), one);
        __m512 gy = _mm512_sub_ps(_mm512_div_ps(_mm512_div_ps(py, pzs), vsy), one);
        gx = _mm512_mask_blend_ps(behind, gx, _mm512_set1_ps(-99.0f));
        gy = _mm512_mask_blend_ps(behind, gy, _mm512_set1_ps(-99.0f));
        const __m512 ix = _mm512_mul_ps(_mm512_add_ps(gx, one), vsx), iy = _mm512_mul_ps(_mm512_add_ps(gy, one), vsy);
        const __m512 xw = _mm512_floor_ps(ix), yn = _mm512_floor_ps(iy);
        const __m512 fw = _mm512_sub_ps(ix, xw), fe = _mm512_sub_ps(one, fw);
        const __m512 fn = _mm512_sub_ps(iy, yn), fs = _mm512_sub_ps(one, fn);
        const __mmask16 inside = _mm512_cmp_ps_mask(xw, _mm512_set1_ps(-2.0f), _CMP_GT_OQ)
            & _mm512_cmp_ps_mask(xw, _mm512_set1_ps((float)w), _CMP_LT_OQ)
            & _mm512_cmp_ps_mask(yn, _mm512_set1_ps(-2.0f), _CMP_GT_OQ)
            & _mm512_cmp_ps_mask(yn, _mm512_set1_ps((float)h), _CMP_LT_OQ);
        const __m512i xi = _mm512_cvttps_epi32(_mm512_maskz_mov_ps(inside, xw));
        const __m512i yi = _mm512_cvttps_epi32(_mm512_maskz_mov_ps(inside, yn));
        const __m512i vw = _mm512_set1_epi32(w), vh = _mm512_set1_epi32(h), z = _mm512_setzero_si512();
        const __m512i xi1 = _mm512_add_epi32(xi, _mm512_set1_epi32(1)), yi1 = _mm512_add_epi32(yi, _mm512_set1_epi32(1));
        const __mmask16 okx0 = _mm512_cmpge_epi32_mask(xi, z) & _mm512_cmplt_epi32_mask(xi, vw);
        const __mmask16 okx1 = _mm512_cmpge_epi32_mask(xi1, z) & _mm512_cmplt_epi32_mask(xi1, vw);
        const __mmask16 oky0 = inside & _mm512_cmpge_epi32_mask(yi, z) & _mm512_cmplt_epi32_mask(yi, vh);
        const __mmask16 oky1 = inside & _mm512_cmpge_epi32_mask(yi1, z) & _mm512_cmplt_epi32_mask(yi1, vh);
        const __m512i vc = _mm512_set1_epi32(c), neg = _mm512_set1_epi32(-1);
        const __m512i o = _mm512_mullo_epi32(_mm512_add_epi32(_mm512_mullo_epi32(yi, vw), xi), vc);
        const __m512i wc = _mm512_set1_epi32(w * c);
        _mm512_storeu_si512(off[0], _mm512_mask_blend_epi32(oky0 & okx0, neg, o));
        _mm512_storeu_si512(off[1], _mm512_mask_blend_epi32(oky0 & okx1, neg, _mm512_add_epi32(o, vc)));
        _mm512_storeu_si512(off[2], _mm512_mask_blend_epi32(oky1 & okx0, neg, _mm512_add_epi32(o, wc)));
        _mm512_storeu_si512(off[3], _mm512_mask_blend_epi32(oky1 & okx1, neg, _mm512_add_epi32(_mm512_add_epi32(o, wc), vc)));
        _mm512_storeu_ps(wt[0], _mm512_maskz_mov_ps(oky0 & okx0, _mm512_mul_ps(fs, fe)));
        _mm512_storeu_ps(wt[1], _mm512_maskz_mov_ps(oky0 & okx1, _mm512_mul_ps(fs, fw)));
        _mm512_storeu_ps(wt[2], _mm512_maskz_mov_ps(oky1 & okx0, _mm512_mul_ps(fn, fe)));
        _mm512_storeu_ps(wt[3], _mm512_maskz_mov_ps(oky1 & okx1, _mm512_mul_ps(fn, fw)));
    }
#elif defined(__AVX2__)
    for (int p0 = 0; p0 < n; p0 += 8) {  /* the same, 8 pixels per vector, masks as all-ones lanes */
        const __m256i lm = _mm256_cmpgt_epi32(_mm256_set1_epi32(n - p0), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        const __m256 one = _mm256_set1_ps(1.0f), vsx = _mm256_set1_ps(sx), vsy = _mm256_set1_ps(sy);
        const __m256 d = _mm256_maskload_ps(dep + p0, lm);
        const __m256 pz = _mm256_add_ps(_mm256_mul_ps(_mm256_maskload_ps(rz + p0, lm), d), _mm256_set1_ps(trans[2]));
        const __m256 behind = _mm256_cmp_ps(pz, _mm256_set1_ps(1e-6f), _CMP_LT_OQ);
        const __m256 pzs = _mm256_blendv_ps(pz, one, behind);
        const __m256 px = _mm256_add_ps(_mm256_mul_ps(_mm256_maskload_ps(rx + p0, lm), d), _mm256_set1_ps(trans[0]));
        const __m256 py = _mm256_add_ps(_mm256_mul_ps(_mm256_maskload_ps(ry + p0, lm), d), _mm256_set1_ps(trans[1]));
        __m256 gx = _mm256_sub_ps(_mm256_div_ps(_mm256_div_ps(px, pzs), vsx), one);
        __m256 gy = _mm256_sub_ps(_mm256_div_ps(_mm256_div_ps(py, pzs), vsy), one);
        gx = _mm256_blendv_ps(gx, _mm256_set1_ps(-99.0f), behind);
        gy = _mm256_blendv_ps(gy, _mm256_set1_ps(-99.0f), behind);
        const __m256 ix = _mm256_mul_ps(_mm256_add_ps(gx, one), vsx), iy = _mm256_mul_ps(_mm256_add_ps(gy, one), vsy);
        const __m256 xw = _mm256_floor_ps(ix), yn = _mm256_floor_ps(iy);
        const __m256 fw = _mm256_sub_ps(ix, xw), fe = _mm256_sub_ps(one, fw);
        const __m256 fn = _mm256_sub_ps(iy, yn), fs = _mm256_sub_ps(one, fn);
        const __m256 inside = _mm256_and_ps(
            _mm256_and_ps(_mm256_cmp_ps(xw, _mm256_set1_ps(-2.0f), _CMP_GT_OQ),
                          _mm256_cmp_ps(xw, _mm256_set1_ps((float)w), _CMP_LT_OQ)),
            _mm256_and_ps(_mm256_cmp_ps(yn, _mm256_set1_ps(-2.0f), _CMP_GT_OQ),
                          _mm256_cmp_ps(yn, _mm256_set1_ps((float)h), _CMP_LT_OQ)));
        const __m256i xi = _mm256_cvttps_epi32(_mm256_and_ps(inside, xw));
        const __m256i yi = _mm256_cvttps_epi32(_mm256_and_ps(inside, yn));
        const __m256i vw = _mm256_set1_epi32(w), vh = _mm256_set1_epi32(h), m1 = _mm256_set1_epi32(-1);
        const __m256i xi1 = _mm256_add_epi32(xi, _mm256_set1_epi32(1)), yi1 = _mm256_add_epi32(yi, _mm256_set1_epi32(1));
        /* v >= 0 and v < n as v > -1 and n > v */
        const __m256i okx0 = _mm256_and_si256(_mm256_cmpgt_epi32(xi, m1), _mm256_cmpgt_epi32(vw, xi));
        const __m256i okx1 = _mm256_and_si256(_mm256_cmpgt_epi32(xi1, m1), _mm256_cmpgt_epi32(vw, xi1));
        const __m256i ins = _mm256_castps_si256(inside);
        const __m256i oky0 = _mm256_and_si256(ins, _mm256_and_si256(_mm256_cmpgt_epi32(yi, m1), _mm256_cmpgt_epi32(vh, yi)));
        const __m256i oky1 = _mm256_and_si256(ins, _mm256_and_si256(_mm256_cmpgt_epi32(yi1, m1), _mm256_cmpgt_epi32(vh, yi1)));
        const __m256i vc = _mm256_set1_epi32(c);
        const __m256i o = _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(yi, vw), xi), vc);
        const __m256i wc = _mm256_set1_epi32(w * c);
        const __m256i k00 = _mm256_and_si256(oky0, okx0), k01 = _mm256_and_si256(oky0, okx1);
        const __m256i k10 = _mm256_and_si256(oky1, okx0), k11 = _mm256_and_si256(oky1, okx1);
        _mm256_storeu_si256((__m256i *)(off[0] + p0), _mm256_blendv_epi8(m1, o, k00));
        _mm256_storeu_si256((__m256i *)(off[1] + p0), _mm256_blendv_epi8(m1, _mm256_add_epi32(o, vc), k01));
        _mm256_storeu_si256((__m256i *)(off[2] + p0), _mm256_blendv_epi8(m1, _mm256_add_epi32(o, wc), k10));
        _mm256_storeu_si256((__m256i *)(off[3] + p0),
                            _mm256_blendv_epi8(m1, _mm256_add_epi32(_mm256_add_epi32(o, wc), vc), k11));
        _mm256_storeu_ps(wt[0] + p0, _mm256_and_ps(_mm256_castsi256_ps(k00), _mm256_mul_ps(fs, fe)));
        _mm256_storeu_ps(wt[1] + p0, _mm256_and_ps(_mm256_castsi256_ps(k01), _mm256_mul_ps(fs, fw)));
        _mm256_storeu_ps(wt[2] + p0, _mm256_and_ps(_mm256_castsi256_ps(k10), _mm256_mul_ps(fn, fe)));
        _mm256_storeu_ps(wt[3] + p0, _mm256_and_ps(_mm256_castsi256_ps(k11), _mm256_mul_ps(fn, fw)));
    }
#else
    for (int p = 0; p < n; p++) {
        const float d = dep[p];
        const float pz = rz[p] * d + trans[2];
        const int behind = pz < 1e-6f;
        const float pzs = behind ? 1.0f : pz;
        const float px = rx[p] * d + trans[0], py = ry[p] * d + trans[1];
        float gx = px / pzs / sx - 1.0f, gy = py / pzs / sy - 1.0f;
        gx = behind ? -99.0f : gx;
        gy = behind ? -99.0f : gy;
        const float ix = (gx + 1.0f) * sx, iy = (gy + 1.0f) * sy;  /* grid_sample's unnormalize */
        const float xw = floorf(ix), yn = floorf(iy);
        const float fw = ix - xw, fe = 1.0f - fw, fn = iy - yn, fs = 1.0f - fn;
        const int inside = (xw > -2.0f) & (xw < (float)w) & (yn > -2.0f) & (yn < (float)h);  /* 0 for NaN */
        const int xi = (int)(inside ? xw : 0.0f), yi = (int)(inside ? yn : 0.0f);
        const int okx0 = (xi >= 0) & (xi < w), okx1 = (xi + 1 >= 0) & (xi + 1 < w);
        const int oky0 = inside & (yi >= 0) & (yi < h), oky1 = inside & (yi + 1 >= 0) & (yi + 1 < h);
        const int o = (yi * w + xi) * c;
        /* nw, ne, sw, se */
        off[0][p] = oky0 & okx0 ? o : -1;
        off[1][p] = oky0 & okx1 ? o + c : -1;
        off[2][p] = oky1 & okx0 ? o + w * c : -1;
        off[3][p] = oky1 & okx1 ? o + w * c + c : -1;
        wt[0][p] = oky0 & okx0 ? fs * fe : 0.0f;
        wt[1][p] = oky0 & okx1 ? fs * fw : 0.0f;
        wt[2][p] = oky1 & okx0 ? fn * fe : 0.0f;
        wt[3][p] = oky1 & okx1 ? fn * fw : 0.0f;
    }
#endif
    const void *rv = FEAT_AT(ref, (y * w + x0) * (long)c);
#if defined(__AVX2__)
    if (c % 8 == 0) {
        /* The same operations in registers: the products 8 channels per vector (gcc had left the
         * c = 8 case scalar), then the channel sum of 8 pixels at a time through 8x8 transposes of
         * the tile (a gather per channel was the loop's largest cost), each lane adding its
         * pixel's channels in order from 0, as the scalar form. */
        const __m256 z8 = _mm256_setzero_ps();
        for (int p = 0; p < n; p++) {
            const void *a = off[0][p] >= 0 ? FEAT_AT(src, off[0][p]) : zero;
            const void *b = off[1][p] >= 0 ? FEAT_AT(src, off[1][p]) : zero;
            const void *e = off[2][p] >= 0 ? FEAT_AT(src, off[2][p]) : zero;
            const void *f = off[3][p] >= 0 ? FEAT_AT(src, off[3][p]) : zero;
            const __m256 w0 = _mm256_set1_ps(wt[0][p]), w1 = _mm256_set1_ps(wt[1][p]);
            const __m256 w2 = _mm256_set1_ps(wt[2][p]), w3 = _mm256_set1_ps(wt[3][p]);
            float *t = tile + p * c;
            const void *r = FEAT_AT(rv, (long)p * c);
            for (int ch = 0; ch < c; ch += 8) {
                __m256 v = _mm256_add_ps(z8, _mm256_mul_ps(w0, feat8(a, ch, bf)));
                v = _mm256_add_ps(v, _mm256_mul_ps(w1, feat8(b, ch, bf)));
                v = _mm256_add_ps(v, _mm256_mul_ps(w2, feat8(e, ch, bf)));
                v = _mm256_add_ps(v, _mm256_mul_ps(w3, feat8(f, ch, bf)));
                _mm256_storeu_ps(t + ch, _mm256_mul_ps(v, feat8(r, ch, bf)));
            }
        }
        /* rows n..WB-1 of the tile hold stale or zero values; their sums are never stored */
        float tr[64], accs[WB];
        for (int p0 = 0; p0 < n; p0 += 8) {
            __m256 acc = z8;
            for (int c0 = 0; c0 < c; c0 += 8) {
                transpose8x8(tile + p0 * c + c0, c, tr);
                for (int ch = 0; ch < 8; ch++) acc = _mm256_add_ps(acc, _mm256_loadu_ps(tr + ch * 8));
            }
            _mm256_storeu_ps(accs + p0, acc);
        }
        for (int p = 0; p < n; p++) sim[p] = accs[p] / (float)c;
        return;
    }
#endif
    for (int p = 0; p < n; p++) {
        const void *a = off[0][p] >= 0 ? FEAT_AT(src, off[0][p]) : zero;
        const void *b = off[1][p] >= 0 ? FEAT_AT(src, off[1][p]) : zero;
        const void *e = off[2][p] >= 0 ? FEAT_AT(src, off[2][p]) : zero;
        const void *f = off[3][p] >= 0 ? FEAT_AT(src, off[3][p]) : zero;
        const float w0 = wt[0][p], w1 = wt[1][p], w2 = wt[2][p], w3 = wt[3][p];
        float *t = tile + p * c;
        const void *r = FEAT_AT(rv, (long)p * c);
        /* ((((0 + nw*a) + ne*b) + sw*c) + se*d) * ref, as the scalar form */
#define WARP_PROD(CC) for (int ch = 0; ch < (CC); ch++) \
        t[ch] = ((((0.0f + w0 * FEAT(a, ch)) + w1 * FEAT(b, ch)) + w2 * FEAT(e, ch)) + w3 * FEAT(f, ch)) * FEAT(r, ch)
        switch (c) {
            case 8: WARP_PROD(8); break;
            case 16: WARP_PROD(16); break;
            case 32: WARP_PROD(32); break;
            default: WARP_PROD(c);
        }
#undef WARP_PROD
    }
    /* acc[p] = acc[p] + prod[p, ch], ch in order, 16 pixels at once */
#if defined(__AVX512F__)
    const __m512i idx = _mm512_mullo_epi32(_mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
                                           _mm512_set1_epi32(c));
    __m512 acc = _mm512_setzero_ps();
    for (int ch = 0; ch < c; ch++) acc = _mm512_add_ps(acc, _mm512_i32gather_ps(idx, tile + ch, 4));
    float accs[WB];
    _mm512_storeu_ps(accs, acc);
#else
    float accs[WB] = {0};
    for (int ch = 0; ch < c; ch++)
        for (int p = 0; p < WB; p++) accs[p] = accs[p] + tile[p * c + ch];
#endif
    for (int p = 0; p < n; p++) sim[p] = accs[p] / (float)c;
}

void warp_cost(const void *const *srcs, int nsrc, const void *ref, int feat_bf16, int h, int w, int c,
               const float *rot_xyz, const float *trans, const float *hyp, int d, const float *wgt, float *out,
               int nthreads) {
    const long hw = (long)h * w;
#pragma omp parallel if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    {
        /* c <= 256 (checked by the caller); zero row for corners outside the image */
        float zero[256], tile[WB * 256], sims[16][WB];
        memset(zero, 0, sizeof zero);
        memset(tile, 0, sizeof tile);
        /* One reference row at a time: its D projections lie close together on the epipolar
         * lines, so the source rows they read stay in cache across k (with k outermost over the
         * whole image, every depth slice streamed each source image through the cache again).
         * Within the row, depth is outside the pixel blocks: hyp and out are read and written a
         * row at a time (depth innermost per 16-pixel block had D streams of hyp and out open at
         * once, and their loads missed). Every output is computed as before. */
#pragma omp for schedule(dynamic, 1)
        for (long y = 0; y < h; y++)
            for (long k = 0; k < d; k++) {
              for (int x0 = 0; x0 < w; x0 += WB) {
                const int n = w - x0 < WB ? w - x0 : WB;
                const long q0 = y * w + x0;
                for (int i = 0; i < nsrc; i++) {
                    float *sim = wgt ? sims[i % 16] : out + ((long)i * d + k) * hw + q0;
                    /* a constant flag per call, so each dtype gets its own inlined loop */
                    if (feat_bf16)
                        warp_row_block(srcs[i], ref, 1, h, w, c, rot_xyz + (long)i * 3 * hw, trans + 3 * i,
                                       hyp + k * hw + q0, hw, y, x0, n, zero, tile, sim);
                    else
                        warp_row_block(srcs[i], ref, 0, h, w, c, rot_xyz + (long)i * 3 * hw, trans + 3 * i,
                                       hyp + k * hw + q0, hw, y, x0, n, zero, tile, sim);
                    if (wgt && (i % 16 == 15 || i == nsrc - 1)) {
                        /* fold the finished sources into the running sum, in source order */
                        float *o = out + k * hw + q0;
                        for (int j = i - i % 16; j <= i; j++) {
                            const float *wj = wgt + (long)j * hw + q0;
                            for (int p = 0; p < n; p++) o[p] = j == 0 ? sims[0][p] * wj[p] : o[p] + sims[j % 16][p] * wj[p];
                        }
                    }
                }
                if (wgt) {
                    float *o = out + k * hw + q0;
                    for (int p = 0; p < n; p++) {
                        float ws = wgt[q0 + p];
                        for (int j = 1; j < nsrc; j++) ws = ws + wgt[(long)j * hw + q0 + p];
                        o[p] = o[p] / (ws + 1e-5f);
                    }
                }
              }
            }
    }
}

/* PixelwiseNet in eval mode (layers.PixelwiseNet): per voxel 1 -> c1 -> c2 -> 1 with the eval BNs as
 * affine maps (a, b: torch's own folding, x * a + b) and ReLUs, a sigmoid, then the max over D.
 * sim [D, hw] (one batch element), out [hw]. c1, c2 <= 64.
 *
 * The max is taken over the sigmoid's argument u and the sigmoid applied once per pixel: sigmoid is
 * increasing, so max_k s(u_k) = s(max_k u_k) (NaN stays sticky as in the per-voxel form); this
 * saves D - 1 expf per pixel. The MLP runs 16 pixels per vector, each lane doing the scalar form's
 * operations in its order (mul then add, no FMA), so u is bit-identical. */
static inline float pixelwise_u(float x, int c1, int c2, const float *w0, const float *a0, const float *b0,
                                const float *w1, const float *a1, const float *b1, const float *w2, float bias2) {
    float t1[64], z = 0.0f;
    for (int o = 0; o < c1; o++) {
        const float v = (x * w0[o]) * a0[o] + b0[o];
        t1[o] = v > 0.0f ? v : 0.0f;
    }
    for (int o = 0; o < c2; o++) {
        float acc = 0.0f;
        for (int i = 0; i < c1; i++) acc = acc + t1[i] * w1[o * c1 + i];
        float v = acc * a1[o] + b1[o];
        v = v > 0.0f ? v : 0.0f;
        z = z + v * w2[o];
    }
    return z + bias2;
}

static inline float sigmoid_of(float u) { return 1.0f / (1.0f + expf(-u)); }

void pixelwise_weight(const float *sim, int d, long hw, int c1, int c2, const float *w0, const float *a0,
                      const float *b0, const float *w1, const float *a1, const float *b1, const float *w2,
                      float bias2, float *out, int nthreads) {
    const long nblk = (hw + 15) / 16;
#pragma omp parallel for schedule(dynamic, 16) if (nthreads > 1) num_threads(nthreads > 1 ? nthreads : 1)
    for (long blk = 0; blk < nblk; blk++) {
        const long q0 = blk * 16;
        const int n = hw - q0 < 16 ? (int)(hw - q0) : 16;
#if defined(__AVX512F__)
        const __mmask16 m = n == 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << n) - 1u);
        const __m512 zero = _mm512_setzero_ps();
        __m512 best = _mm512_set1_ps(-INFINITY);
        for (int k = 0; k < d; k++) {
            const __m512 x = _mm512_maskz_loadu_ps(m, sim + k * hw + q0);
            __m512 t1[64], z = zero;
            for (int o = 0; o < c1; o++) {
                const __m512 v = _mm512_add_ps(_mm512_mul_ps(_mm512_mul_ps(x, _mm512_set1_ps(w0[o])),
                                                             _mm512_set1_ps(a0[o])), _mm512_set1_ps(b0[o]));
                t1[o] = _mm512_max_ps(v, zero);  /* v > 0 ? v : +0 (NaN and -0 give +0, as the ternary) */
            }
            for (int o = 0; o < c2; o++) {
                __m512 acc = zero;
                for (int i = 0; i < c1; i++) acc = _mm512_add_ps(acc, _mm512_mul_ps(t1[i], _mm512_set1_ps(w1[o * c1 + i])));
                const __m512 v = _mm512_max_ps(_mm512_add_ps(_mm512_mul_ps(acc, _mm512_set1_ps(a1[o])),
                                                             _mm512_set1_ps(b1[o])), zero);
                z = _mm512_add_ps(z, _mm512_mul_ps(v, _mm512_set1_ps(w2[o])));
            }
            const __m512 u = _mm512_add_ps(z, _mm512_set1_ps(bias2));
            /* best = u where u > best or u is NaN */
            const __mmask16 take = _mm512_cmp_ps_mask(u, best, _CMP_GT_OQ) | _mm512_cmp_ps_mask(u, u, _CMP_UNORD_Q);
            best = _mm512_mask_blend_ps(take, best, u);
        }
        float bu[16];
        _mm512_storeu_ps(bu, best);
        for (int p = 0; p < n; p++) out[q0 + p] = sigmoid_of(bu[p]);
#elif defined(__AVX2__)
        float bu[16];  /* the form above, 8 pixels per vector */
        for (int p0 = 0; p0 < n; p0 += 8) {
            const __m256i lm = _mm256_cmpgt_epi32(_mm256_set1_epi32(n - p0), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
            const __m256 zero = _mm256_setzero_ps();
            __m256 best = _mm256_set1_ps(-INFINITY);
            for (int k = 0; k < d; k++) {
                const __m256 x = _mm256_maskload_ps(sim + k * hw + q0 + p0, lm);
                __m256 t1[64], z = zero;
                for (int o = 0; o < c1; o++) {
                    const __m256 v = _mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(x, _mm256_set1_ps(w0[o])),
                                                                 _mm256_set1_ps(a0[o])), _mm256_set1_ps(b0[o]));
                    t1[o] = _mm256_max_ps(v, zero);  /* NaN and -0 give +0 (the second operand), as the ternary */
                }
                for (int o = 0; o < c2; o++) {
                    __m256 acc = zero;
                    for (int i = 0; i < c1; i++) acc = _mm256_add_ps(acc, _mm256_mul_ps(t1[i], _mm256_set1_ps(w1[o * c1 + i])));
                    const __m256 v = _mm256_max_ps(_mm256_add_ps(_mm256_mul_ps(acc, _mm256_set1_ps(a1[o])),
                                                                 _mm256_set1_ps(b1[o])), zero);
                    z = _mm256_add_ps(z, _mm256_mul_ps(v, _mm256_set1_ps(w2[o])));
                }
                const __m256 u = _mm256_add_ps(z, _mm256_set1_ps(bias2));
                const __m256 take = _mm256_or_ps(_mm256_cmp_ps(u, best, _CMP_GT_OQ), _mm256_cmp_ps(u, u, _CMP_UNORD_Q));
                best = _mm256_blendv_ps(best, u, take);
            }
            _mm256_storeu_ps(bu + p0, best);
        }
        for (int p = 0; p < n; p++) out[q0 + p] = sigmoid_of(bu[p]);
#else
        for (int p = 0; p < n; p++) {
            float best = -INFINITY;
            for (int k = 0; k < d; k++) {
                const float u = pixelwise_u(sim[k * hw + q0 + p], c1, c2, w0, a0, b0, w1, a1, b1, w2, bias2);
                if (u > best || isnan(u)) best = u;
            }
            out[q0 + p] = sigmoid_of(best);
        }
#endif
    }
}
