/* One pass of the edge-aware geometrically consistent aggregation (propagate.aggregate at one
dilation) per pixel, instead of ~20 [D,h,w] tensors per neighbour.

Same operations as propagate.gcp_neighbours + aggregate: for each of the 9 neighbours j at
dilation r (replicate borders, row-major order, centre 4), the ratio rho_j = n_j.r_c / n_j.r_j,
the fractional index idx_k = A_j + k B_j into j's own hypothesis list, its linear interpolation
with zero outside the list (fading over one interval), weighted by exp(-|I_j - I_c| / gamma);
out = sum(val a) / (sum(wt a) + 1e-6). The weights a come in from torch (its vectorised exp is not
expf), the rest is the torch path's operations in its order, torch's addcmul as fmaf (it rounds
once), so with -ffp-contract=off the volume is the same floats (tests/depth/test_classic_kernels.py).

  cost   [D,h,w]   similarity volume; out [D,h,w] (not the same buffer)
  first, step [h,w] the pixel's first hypothesis and spacing (in 1/depth when inverse)
  normal [3,h,w] or NULL (rho = 1); ray [3,h,w] (u, v, 1) of each pixel
  aw     [9,h,w]   edge weights exp(-|I_j - I_c| / gamma) of the neighbours at this dilation
  plain  1 = no normals and hypotheses shared by all pixels: each neighbour's own cost at the
         same index (gcp_neighbours' fast case)
  buf    [h*w*(D+3) + 2*D] scratch: the volume pixel-major with a zero slab before and two after
*/
#include <math.h>
#include <string.h>

static int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

void gcp_aggregate(const float *restrict cost, int D, int h, int w, const float *restrict first,
                   const float *restrict step, const float *restrict normal, const float *restrict ray,
                   const float *restrict aw, int r, int inverse, int plain,
                   float *restrict out, float *restrict buf) {
    const long hw = (long)h * w;
    const int L = D + 3;
    float *restrict vol = buf, *restrict num = buf + hw * L, *restrict den = num + D;
    /* pixel-major copy: column p is vol[p*L .. p*L+L), index i+1 holds hypothesis i */
    for (long p = 0; p < hw; p++) {
        float *restrict col = vol + p * L;
        col[0] = 0.0f;
        col[D + 1] = col[D + 2] = 0.0f;
    }
    for (int k = 0; k < D; k++)
        for (long p = 0; p < hw; p++) vol[p * L + k + 1] = cost[k * hw + p];
    const float c = 0.5f * (float)(D - 1);
    for (int y = 0; y < h; y++) {
        for (int x = 0; x < w; x++) {
            const long pc = (long)y * w + x;
            memset(num, 0, sizeof(float) * D);
            memset(den, 0, sizeof(float) * D);
            for (int dy = -1; dy <= 1; dy++) {
                for (int dx = -1; dx <= 1; dx++) {
                    const long pn = (long)clampi(y + dy * r, 0, h - 1) * w + clampi(x + dx * r, 0, w - 1);
                    const float a = aw[((dy + 1) * 3 + dx + 1) * hw + pc];
                    const float *restrict col = vol + pn * L;
                    if (plain || (dy == 0 && dx == 0)) {
                        const float *restrict own = plain ? col : vol + pc * L;
                        for (int k = 0; k < D; k++) {
                            num[k] = fmaf(own[k + 1], a, num[k]);
                            den[k] = fmaf(1.0f, a, den[k]);
                        }
                        continue;
                    }
                    float rho = 1.0f;
                    if (normal) {
                        const float n0 = normal[pn], n1 = normal[hw + pn], n2 = normal[2 * hw + pn];
                        const float nu = n0 * ray[pc] + n1 * ray[hw + pc] + n2 * ray[2 * hw + pc];
                        float dn = n0 * ray[pn] + n1 * ray[hw + pn] + n2 * ray[2 * hw + pn];
                        if (fabsf(dn) < 1e-8f) dn = dn > 0.0f ? 1e-8f : (dn < 0.0f ? -1e-8f : 0.0f);
                        rho = nu / dn;
                        if (!isfinite(rho)) rho = 1.0f;
                    }
                    float A, B;
                    if (inverse) {
                        A = (first[pc] / rho - first[pn]) / step[pn];
                        B = step[pc] / (rho * step[pn]);
                    } else {
                        A = (rho * first[pc] - first[pn]) / step[pn];
                        B = rho * step[pc] / step[pn];
                    }
                    if (!isfinite(A)) A = -2.0f;
                    if (!isfinite(B)) B = 0.0f;
                    for (int k = 0; k < D; k++) {
                        float idx = fmaf((float)k, B, A);
                        float wt = c + 1.0f - fabsf(idx - c);
                        wt = wt < 0.0f ? 0.0f : (wt > 1.0f ? 1.0f : wt);
                        idx = idx < -1.0f ? -1.0f : (idx > (float)D ? (float)D : idx);
                        const float fl = floorf(idx), frac = idx - fl;
                        const int i0 = (int)fl + 1;
                        const float v0 = col[i0];
                        const float val = fmaf(frac, col[i0 + 1] - v0, v0);
                        num[k] = fmaf(val, a, num[k]);
                        den[k] = fmaf(wt, a, den[k]);
                    }
                }
            }
            for (int k = 0; k < D; k++) out[k * hw + pc] = num[k] / (den[k] + 1e-6f);
        }
    }
}
