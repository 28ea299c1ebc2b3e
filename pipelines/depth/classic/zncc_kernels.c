/* Windowed ZNCC of a warped-source volume against the reference (cost.zncc_volume) in one pass.

The torch path concatenates [J, J*J, J*ref] (3 planes per source and hypothesis), box-filters them
with two avg_pool2d calls and combines the window sums in ~8 more elementwise passes; here each
plane is read once, its three row sums are kept in a scratch plane and the column sums and the
ZNCC's numerator and squared denominator are computed row by row. The sums run in the order
avg_pool2d's CPU kernel uses (left to right, then top to bottom, each divided by its count of
in-image pixels, count_include_pad=False) and the formula is the torch path's, so with
-ffp-contract=off the two are the same floats; the square root, the division, the clamp and the
invalid pixels are left to torch (its vectorised sqrt is not sqrtf), so the ZNCC is the same too
(tests/depth/test_classic_kernels.py).

Layouts (float32 / uint8, rows contiguous):
  J      plane (s, d) at J + s * s_stride + d * h * w, [h,w] each (the warp's output, sliced)
  ref    [h,w] reference luma; mu_r, var_r [h,w] its window mean and variance (cost.ref_stats)
  cov    [S,D,h,w] window covariance of reference and source
  den    [S,D,h,w] (var_r + eps) (var_j + eps), the ZNCC's squared denominator
  buf    [3,h,w] + [3,w] scratch
*/
#include <math.h>

/* Row sums of a, a*a, a*r over [x-p, x+p] clipped to the row, divided by the count. Offsets
   outer and pixels inner (vectorised); each pixel still adds its window left to right from 0. */
static void row_sums(const float *restrict a, const float *restrict r, int w, int p, float *restrict s1,
                     float *restrict s2, float *restrict s3) {
    for (int x = 0; x < w; x++) s1[x] = s2[x] = s3[x] = 0.0f;
    for (int o = -p; o <= p; o++) {
        const int x0 = o < 0 ? -o : 0, x1 = o > 0 ? w - o : w;
        for (int x = x0; x < x1; x++) {
            const float v = a[x + o];
            s1[x] += v;
            s2[x] += v * v;
            s3[x] += v * r[x + o];
        }
    }
    for (int x = 0; x < w; x++) {
        const int lo = x - p < 0 ? 0 : x - p, hi = x + p > w - 1 ? w - 1 : x + p;
        const float n = (float)(hi - lo + 1);
        s1[x] /= n;
        s2[x] /= n;
        s3[x] /= n;
    }
}

void zncc_box(const float *restrict J, long s_stride, int S, int D, int h, int w, const float *restrict ref,
              const float *restrict mu_r, const float *restrict var_r, int k, float eps, float *restrict cov,
              float *restrict den, float *restrict buf) {
    const int p = k / 2;
    const long hw = (long)h * w;
    float *restrict h1 = buf, *restrict h2 = buf + hw, *restrict h3 = buf + 2 * hw;
    float *restrict c1 = buf + 3 * hw, *restrict c2 = c1 + w, *restrict c3 = c2 + w;
    for (int s = 0; s < S; s++) {
        for (int d = 0; d < D; d++) {
            const float *restrict a = J + s * s_stride + (long)d * hw;
            const long plane = ((long)s * D + d) * hw;
            for (int y = 0; y < h; y++)
                row_sums(a + (long)y * w, ref + (long)y * w, w, p, h1 + (long)y * w, h2 + (long)y * w,
                         h3 + (long)y * w);
            for (int y = 0; y < h; y++) {
                const int y0 = y - p < 0 ? 0 : y - p, y1 = y + p > h - 1 ? h - 1 : y + p;
                for (int x = 0; x < w; x++) c1[x] = c2[x] = c3[x] = 0.0f;
                for (int i = y0; i <= y1; i++) {
                    const float *restrict r1 = h1 + (long)i * w, *restrict r2 = h2 + (long)i * w,
                                          *restrict r3 = h3 + (long)i * w;
                    for (int x = 0; x < w; x++) {
                        c1[x] += r1[x];
                        c2[x] += r2[x];
                        c3[x] += r3[x];
                    }
                }
                const float n = (float)(y1 - y0 + 1);
                const float *restrict mr = mu_r + (long)y * w, *restrict vr = var_r + (long)y * w;
                float *restrict co = cov + plane + (long)y * w, *restrict dn = den + plane + (long)y * w;
                for (int x = 0; x < w; x++) {
                    const float mu = c1[x] / n, ejj = c2[x] / n, erj = c3[x] / n;
                    float var_j = ejj - mu * mu;
                    var_j = var_j > 0.0f ? var_j : 0.0f;
                    co[x] = erj - mr[x] * mu;
                    dn[x] = (vr[x] + eps) * (var_j + eps);
                }
            }
        }
    }
}

/* cost.best_k_mean: per element of [D,h,w] the mean of the k best of S sources' values, over those
   among the k that see the pixel (> -1; at least one). sim [S,M] (M = D*h*w), out [M]. The k best
   in descending order (ties keep the lower source first, as a stable sort), summed in that order
   as torch's cumsum does, so the result is the torch path's float. k <= S <= 64. */
void best_k_mean(const float *restrict sim, int S, long M, int k, float *restrict out) {
    for (long m = 0; m < M; m++) {
        float top[64];
        int n = 0;
        for (int s = 0; s < S; s++) {
            const float v = sim[(long)s * M + m];
            /* insertion into the descending list of the best k so far */
            int i = n < k ? n++ : k;
            if (i == k && !(v > top[k - 1])) continue;
            if (i == k) i = k - 1;
            while (i > 0 && v > top[i - 1]) {
                top[i] = top[i - 1];
                i--;
            }
            top[i] = v;
        }
        int seen = 0;
        for (int i = 0; i < k; i++) seen += top[i] > -1.0f;
        if (seen < 1) seen = 1;
        float sum = 0.0f;
        for (int i = 0; i < seen; i++) sum += top[i];
        out[m] = sum / (float)seen;
    }
}
