/* The forward-backward round trip of candidate depths through one source (geometric._round_trips)
in one pass per pixel, as agreement codes.

The torch path computes the source pixel, the nearest source depth, the point carried back and
its error as ~25 tensors of [N,h,w] per source; here each pixel's round trip stays in registers.
The arithmetic is the torch path's, operation by operation (the per-pixel rays a = K_j R r come in
from torch), so with -ffp-contract=off the codes are the same (tests/depth/test_classic_kernels.py).

  cand   [N,h,w]  candidate reference depths (<= 0: none)
  a      [3,h,w]  K_j R r_p per reference pixel; b [3] K_j t (the source pixel is a * cand + b)
  dj     [hs,ws]  the source's depth map (<= 0: none)
  M      [3,3]    K_0 R^T K_j^-1, c [3] -K_0 R^T t (the point carried back to the reference)
  px2    squared pixel tolerance, rel the relative depth tolerance
  out    [N,h,w]  uint8: bit 0 = the source saw the point and it comes back within the pixel
                  tolerance, bit 1 = also its depth within rel (set only with bit 0)
*/
#include <math.h>

void round_trip(const float *restrict cand, int N, int h, int w, const float *restrict a,
                const float *restrict b, const float *restrict dj, int hs, int ws, const float *restrict M,
                const float *restrict c, float px2, float rel, unsigned char *restrict out) {
    const long hw = (long)h * w;
    const float *restrict a0 = a, *restrict a1 = a + hw, *restrict a2 = a + 2 * hw;
    for (int n = 0; n < N; n++) {
        const float *restrict cd = cand + n * hw;
        unsigned char *restrict o = out + n * hw;
        for (int y = 0; y < h; y++) {
            for (int x = 0; x < w; x++) {
                const long p = (long)y * w + x;
                const float d = cd[p];
                const float hx = a0[p] * d + b[0], hy = a1[p] * d + b[1], hz = a2[p] * d + b[2];
                const float zs = hz > 1e-9f ? hz : 1e-9f;
                const float u = hx / zs, v = hy / zs;
                /* nearest source pixel: round half to even, as torch.round */
                const float ru = rintf(u), rv = rintf(v);
                const int inside = ru >= 0.0f && ru <= (float)(ws - 1) && rv >= 0.0f && rv <= (float)(hs - 1);
                const float ds = inside ? dj[(long)rv * ws + (long)ru] : 0.0f;
                if (!(inside && ds > 0.0f && hz > 0.0f && d > 0.0f)) {
                    o[p] = 0;
                    continue;
                }
                const float gx = ds * (M[0] * u + M[1] * v + M[2]) + c[0];
                const float gy = ds * (M[3] * u + M[4] * v + M[5]) + c[1];
                const float gz = ds * (M[6] * u + M[7] * v + M[8]) + c[2];
                const float gzs = gz > 1e-9f ? gz : 1e-9f;
                const float ex = gx / gzs - (float)x, ey = gy / gzs - (float)y;
                const float err2 = ex * ex + ey * ey;
                const float dz = gz - d;
                const int pix = err2 < px2;
                o[p] = (unsigned char)(pix | ((pix && fabsf(dz) < rel * d) << 1));
            }
        }
    }
}
