/* PatchMatch's slanted-window cost (patchmatch.plane_cost) in one pass per pixel and source.

The torch path builds the window's homogeneous source points, the sampling grid, the samples and
the three weighted sums as separate tensors ([S,X,N] each, ~12 passes over memory per window row);
here each sample is computed, bilinearly read and accumulated while it is in registers, a tile of
pixels at a time so that every row it touches stays in L1, with the pixel loop vectorised (AVX2 /
AVX512 gathers). The torch path's sampling (grid_sample bilinear, border padding,
align_corners=True) in lerp form, so the two agree to float rounding
(tests/depth/test_classic_patchmatch.py). 2.6x the torch path's refinement at 320x240 (the first
version, untiled with a scalar sampling loop, was 0.9x quiet).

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
  buf  [3,TILE]  scratch (the three sums of a tile)
*/
#include <math.h>

/* Pixels per tile: a tile's rows of h0/hx/hy, weights and sums (~17 x TILE floats) stay in L1
   while its 4 x 25 (source, offset) passes run; untiled, each pass streamed ~2.6 MB at 320x240. */
#define TILE 256  /* = PM_TILE in patchmatch.py, which sizes buf: change both together */
/* max/min as comparisons: GCC 12 vectorises these where fmaxf/fminf block the loop (a NaN
   gives the second operand either way, as fmaxf(NaN, y) = y). */
#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define MIN(a, b) ((a) < (b) ? (a) : (b))

/* One window offset (oy, ox) over a tile's T pixels: project, read bilinearly, accumulate. Not
   inlined: inside plane_cost's loop nest GCC 12 does not vectorise the gathers, on its own it does. */
__attribute__((noinline)) static void window_sample(const float *restrict img, int w, int h, int T, const float *restrict a0,
                          const float *restrict a1, const float *restrict a2, const float *restrict x0,
                          const float *restrict x1, const float *restrict x2, const float *restrict y0,
                          const float *restrict y1, const float *restrict y2, float oy, float ox,
                          const float *restrict wto, const float *restrict wio, float *restrict sJ,
                          float *restrict sJJ, float *restrict sIJ) {
    const float sx = 0.5f * (float)(w - 1), sy = 0.5f * (float)(h - 1);
    const float wmax = (float)(w - 1), hmax = (float)(h - 1);
    for (int n = 0; n < T; n++) {
        /* where the window sample lands in the source */
        const float u0 = a0[n] + oy * y0[n] + ox * x0[n];
        const float u1 = a1[n] + oy * y1[n] + ox * x1[n];
        const float z = MAX(a2[n] + oy * y2[n] + ox * x2[n], 1e-9f);
        /* normalised -> pixel (align_corners=True), then border padding */
        const float ix = MIN(MAX((u0 / z + 1.0f) * sx, 0.0f), wmax);
        const float iy = MIN(MAX((u1 / z + 1.0f) * sy, 0.0f), hmax);
        int xi = (int)ix, yi = (int)iy;
        xi = xi < w - 2 ? xi : w - 2;
        yi = yi < h - 2 ? yi : h - 2;
        const float fx = ix - (float)xi, fy = iy - (float)yi;
        const int i = yi * w + xi;
        const float v00 = img[i], v01 = img[i + 1], v10 = img[i + w], v11 = img[i + w + 1];
        /* on the last column / row (fx or fy 1 after the clamp) the sample is that pixel itself,
           exactly as an unclamped cell with weight 0 on its outside neighbour gives it */
        const float top = fx == 1.0f ? v01 : v00 + fx * (v01 - v00);
        const float bot = fx == 1.0f ? v11 : v10 + fx * (v11 - v10);
        const float J = fy == 1.0f ? bot : top + fy * (bot - top);
        const float wJ = wto[n] * J;
        sJ[n] += wJ;
        sJJ[n] += wJ * J;
        sIJ[n] += wio[n] * J;
    }
}

/* Loops: tile of pixels, source, window offset, then the tile's pixels innermost, so the compiler
   vectorises the pixel loop (the four image reads become gathers). Needs h, w >= 2 (patchmatch.py
   takes the torch path otherwise): the cell's top-left corner is clamped to (w-2, h-2), so its
   four reads stay in the image, and a sample on the last row or column reads it with weight 1. */
void plane_cost(const float *restrict src, int S, int h, int w, int N, const float *restrict h0,
                const float *restrict hx, const float *restrict hy, int O, const float *restrict dy,
                const float *restrict dx, const float *restrict wt, const float *restrict wi,
                const float *restrict mI, const float *restrict varI, float eps,
                const float *restrict d, float *restrict out, float *restrict buf) {
    const long SN = (long)S * N;
    float *restrict sJ = buf, *restrict sJJ = buf + TILE, *restrict sIJ = buf + 2 * TILE;
    for (int t0 = 0; t0 < N; t0 += TILE) {
        const int T = N - t0 < TILE ? N - t0 : TILE;
        for (int s = 0; s < S; s++) {
            const float *restrict img = src + (long)s * h * w;
            const long r = (long)s * N + t0;
            const float *restrict a0 = h0 + r, *restrict a1 = a0 + SN, *restrict a2 = a1 + SN;
            const float *restrict x0 = hx + r, *restrict x1 = x0 + SN, *restrict x2 = x1 + SN;
            const float *restrict y0 = hy + r, *restrict y1 = y0 + SN, *restrict y2 = y1 + SN;
            for (int n = 0; n < T; n++) sJ[n] = sJJ[n] = sIJ[n] = 0.0f;
            for (int o = 0; o < O; o++) {
                const float oy = dy[o], ox = dx[o];
                const float *restrict wto = wt + (long)o * N + t0, *restrict wio = wi + (long)o * N + t0;
                window_sample(img, w, h, T, a0, a1, a2, x0, x1, x2, y0, y1, y2, oy, ox, wto, wio, sJ, sJJ, sIJ);
            }
            const float *restrict m = mI + t0, *restrict v = varI + t0, *restrict dd = d + t0;
            float *restrict os = out + r;
            for (int n = 0; n < T; n++) {
                const float var_j = fmaxf(sJJ[n] - sJ[n] * sJ[n], 0.0f);
                const float ncc = fminf(fmaxf((sIJ[n] - m[n] * sJ[n]) / sqrtf(v[n] * (var_j + eps)), -1.0f), 1.0f);
                const float zc = fmaxf(a2[n], 1e-9f);
                const int ok = a2[n] > 1e-9f && fabsf(a0[n] / zc) <= 1.0f && fabsf(a1[n] / zc) <= 1.0f && dd[n] > 0.0f;
                os[n] = ok ? 1.0f - ncc : 2.0f;
            }
        }
    }
}
