/* PatchMatch's slanted-window cost (patchmatch.plane_cost) in one pass per pixel and source.

The torch path builds the window's homogeneous source points, the sampling grid, the samples and
the three weighted sums as separate tensors ([S,X,N] each, ~12 passes over memory per window row);
here each sample is computed, bilinearly read and accumulated while it is in registers. Same
arithmetic as the torch path (grid_sample bilinear, border padding, align_corners=True), so the two
agree to float rounding (tests/depth/test_classic_patchmatch.py).

Layouts (float32, C-contiguous):
  src  [S,h,w]   source luma
  h0   [3,S,N]   homogeneous normalised source point of each pixel's window centre
  hx   [3,S,N]   its change per window pixel in x ...
  hy   [3,S,N]   ... and in y
  dy, dx [O]     window offsets (pixels)
  wt, wi [O,N]   bilateral weights (sum 1 per pixel) and weights x reference intensity
  mI, varI [N]   weighted mean and variance (+ eps) of the reference window
  d    [N]       depth (<= 0: invalid)
  out  [S,N]     1 - ZNCC in [0, 2]; 2 where the centre leaves the source or d <= 0
  buf  [5,N]     scratch (the three sums and the sample positions)
*/
#include <math.h>

/* Loops: source, window offset, then pixels innermost, so the compiler vectorises the pixel loop
   (the four image reads become gathers) and the sums live in three rows of N floats. */
void plane_cost(const float *restrict src, int S, int h, int w, int N, const float *restrict h0,
                const float *restrict hx, const float *restrict hy, int O, const float *restrict dy,
                const float *restrict dx, const float *restrict wt, const float *restrict wi,
                const float *restrict mI, const float *restrict varI, float eps,
                const float *restrict d, float *restrict out, float *restrict buf) {
    const long SN = (long)S * N;
    const float sx = 0.5f * (float)(w - 1), sy = 0.5f * (float)(h - 1);
    const float wmax = (float)(w - 1), hmax = (float)(h - 1);
    float *restrict sJ = buf, *restrict sJJ = buf + N, *restrict sIJ = buf + 2 * (long)N;
    float *restrict px = buf + 3 * (long)N, *restrict py = buf + 4 * (long)N;
    for (int s = 0; s < S; s++) {
        const float *restrict img = src + (long)s * h * w;
        const float *restrict a0 = h0 + (long)s * N, *restrict a1 = a0 + SN, *restrict a2 = a1 + SN;
        const float *restrict x0 = hx + (long)s * N, *restrict x1 = x0 + SN, *restrict x2 = x1 + SN;
        const float *restrict y0 = hy + (long)s * N, *restrict y1 = y0 + SN, *restrict y2 = y1 + SN;
        for (int n = 0; n < N; n++) sJ[n] = sJJ[n] = sIJ[n] = 0.0f;
        for (int o = 0; o < O; o++) {
            const float oy = dy[o], ox = dx[o];
            const float *restrict wto = wt + (long)o * N, *restrict wio = wi + (long)o * N;
            /* pass 1 (vectorised): where each window sample lands in the source */
            for (int n = 0; n < N; n++) {
                const float u0 = a0[n] + oy * y0[n] + ox * x0[n];
                const float u1 = a1[n] + oy * y1[n] + ox * x1[n];
                const float z = fmaxf(a2[n] + oy * y2[n] + ox * x2[n], 1e-9f);
                /* normalised -> pixel (align_corners=True), then border padding */
                px[n] = fminf(fmaxf((u0 / z + 1.0f) * sx, 0.0f), wmax);
                py[n] = fminf(fmaxf((u1 / z + 1.0f) * sy, 0.0f), hmax);
            }
            /* pass 2: bilinear reads and the weighted sums */
            for (int n = 0; n < N; n++) {
                const float ix = px[n], iy = py[n];
                const int xi = (int)ix, yi = (int)iy;
                const float fx = ix - (float)xi, fy = iy - (float)yi;
                const int xs = xi + 1 < w ? 1 : 0;
                const float *r0 = img + yi * w + xi;
                const float *r1 = yi + 1 < h ? r0 + w : r0;
                const float top = r0[0] + fx * (r0[xs] - r0[0]), bot = r1[0] + fx * (r1[xs] - r1[0]);
                const float J = top + fy * (bot - top);
                const float wJ = wto[n] * J;
                sJ[n] += wJ;
                sJJ[n] += wJ * J;
                sIJ[n] += wio[n] * J;
            }
        }
        for (int n = 0; n < N; n++) {
            const float var_j = fmaxf(sJJ[n] - sJ[n] * sJ[n], 0.0f);
            const float ncc = fminf(fmaxf((sIJ[n] - mI[n] * sJ[n]) / sqrtf(varI[n] * (var_j + eps)), -1.0f), 1.0f);
            const float zc = fmaxf(a2[n], 1e-9f);
            const int ok = a2[n] > 1e-9f && fabsf(a0[n] / zc) <= 1.0f && fabsf(a1[n] / zc) <= 1.0f && d[n] > 0.0f;
            out[(long)s * N + n] = ok ? 1.0f - ncc : 2.0f;
        }
    }
}
