"""Fast CPU/GPU GoConv3D core: GCP gather + aggregation conv as one cache-sized, pixel-major GEMM.

Same operator as :func:`gcp.gcp_conv` (gomvs.md 1.7) and the same index formula, evaluated so that
memory traffic stays small, which is what bounds the gather on a CPU:

- **Pixel-major layout.** Volumes are kept physically as ``[B, h, w, D, C]`` (C innermost; as a
  tensor they are a [B,C,D,h,w] *view*, see :func:`to_logical`). One pixel's whole cost column is
  then D*C contiguous values, so the 9 neighbours of an output pixel read 9 small contiguous blocks,
  and the two depth taps floor(idx), floor(idx)+1 of a sample are *adjacent* rows: one gather of a
  2C "pair row" (an overlapping view, no copy) fetches both.
- **Cache-sized bands.** The 9x gathered tensor is built for a few output rows at a time
  (``FAST_ELEMS`` elements, a few MB) and consumed at once, so it never leaves the cache; the
  previous 64M-element bands were bound by DRAM writes.
- **Aggregation conv as a GEMM.** The (3,1,1) conv over 9C channels is
  ``Y = G[P*D, 9C] @ W[9C, 3*C_out]`` followed by a shift-add over the three depth taps (zero
  padding of 1 in depth), so the output is produced directly in the pixel-major layout (no
  permute copies); bf16 GEMMs go to oneDNN (AMX where the CPU has it).

Rounding differs from the conv3d path only by summation order (~1e-6 relative in fp32).
"""

from __future__ import annotations

import ctypes
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from . import native, profile
from .gcp import K2, _out_size, depth_ratio, index_taps_, neighbour_coords

# Band budget for the gathered tensor (elements): small enough to stay in L2/L3 cache.
FAST_ELEMS = 1 << 20


def to_pixel_major(x: Tensor) -> Tensor:
    """Logical [B,C,D,h,w] (any strides) -> physical [B,h,w,D,C] (a no-op view for our outputs)."""
    return x.permute(0, 3, 4, 2, 1)


def to_logical(xp: Tensor) -> Tensor:
    """Physical [B,h,w,D,C] -> logical [B,C,D,h,w] view (what the rest of the network indexes)."""
    return xp.permute(0, 4, 3, 1, 2)


def pixel_shuffle_pixel_major(y: Tensor, r: int = 2) -> Tensor:
    """Physical [B,h,w,D,C*r*r] -> [B,r*h,r*w,D,C]; channel order (c, r_y, r_x) as the official shuffle."""
    b, h, w, d, c4 = y.shape
    c = c4 // (r * r)
    y = y.reshape(b, h, w, d, c, r, r).permute(0, 1, 5, 2, 6, 3, 4)  # [B,h,r_y,w,r_x,D,C]
    return y.reshape(b, h * r, w * r, d, c)


def pair_rows(x: Tensor, dtype: torch.dtype = torch.float32) -> tuple[Tensor, int]:
    """x [B,C,D,h,w] -> (pairs [R, 2C] in dtype, D+3): row r of pixel q holds depth slices (r-1, r) of q.

    Depth is zero-padded to slices -1, D, D+1 (grid_sample's zero padding: with the index clamped
    to [-1, D] both taps of every sample land inside the padded column). ``pairs`` is an overlapping
    view of the padded volume, so fetching one row reads both taps at once.
    """
    b, c, d, h, w = x.shape
    xp = x.new_empty((b, h, w, d + 3, c), dtype=dtype)
    xp[:, :, :, 0] = 0
    xp[:, :, :, d + 1:] = 0
    xp[:, :, :, 1:d + 1] = to_pixel_major(x)  # one copy: layout change and dtype cast together
    flat = xp.view(-1)
    return flat.as_strided((flat.numel() // c - 1, 2 * c), (c, 1)), d + 3


def gemm_weight(weight: Tensor) -> Tensor:
    """Aggregation weight [C_out, C*9, 3, 1, 1] (channel c*9+j) -> [9*C, 3*C_out], rows (j, c), cols (t, o)."""
    co, c9 = weight.shape[:2]
    wt = weight.reshape(co, c9 // K2, K2, 3)  # [o, c, j, t]
    return wt.permute(2, 1, 3, 0).reshape(c9, 3 * co).contiguous()


def layer_geometry(hyp: Tensor, normal: Tensor, K: Tensor, stride: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-layer float32 geometry, computed once (all small next to the 9x volume).

    Returns centre hypotheses [B,h',w',D], rho_j [B,h',w',9] and each neighbour's first two
    hypotheses hyp_j[0], hyp_j[1] [B,h',w',9] (all at output pixels; neighbours replicate-clamped).
    """
    b, d, h, w = hyp.shape
    rows = neighbour_coords(h, stride, device=hyp.device)  # [3, h']
    cols = neighbour_coords(w, stride, device=hyp.device)  # [3, w']
    hyp = hyp.to(torch.float32)
    centre = hyp[:, :, rows[1]][:, :, :, cols[1]].permute(0, 2, 3, 1).contiguous()
    first = hyp[:, 0:2, rows[:, :, None, None], cols[None, None, :, :]]  # [B,2,3,h',3,w']
    first = first.permute(0, 1, 3, 5, 2, 4).reshape(b, 2, rows.shape[1], cols.shape[1], K2)
    ratio = depth_ratio(normal, K, stride).permute(0, 2, 3, 1).contiguous()
    return centre, ratio, first[:, 0].contiguous(), first[:, 1].contiguous()


def _band(x: Tensor, pairs: Tensor, dpad: int, geo: tuple[Tensor, Tensor, Tensor, Tensor], wm: Tensor,
          stride: int, inverse: bool, r0: int, r1: int) -> Tensor:
    """Output rows r0..r1 of the layer: [B, r, w', D, C_out] in wm's dtype (pixel-major).

    pairs: :func:`pair_rows` of x (float32), geo: :func:`layer_geometry`, wm: :func:`gemm_weight`.
    """
    b, c, d, h, w = x.shape
    rows = neighbour_coords(h, stride, r0, r1, x.device)  # [3, r]
    cols = neighbour_coords(w, stride, device=x.device)  # [3, w']
    nr, nc = rows.shape[1], cols.shape[1]
    centre, ratio, h0, h1 = (g[:, r0:r1] for g in geo)
    # Official formula and operation order: idx = (rho_j * hyp_c[k] - hyp_j[0]) / (hyp_j[1] - hyp_j[0]),
    # broadcast straight into the GEMM's row order [B,r,w',D,9] (rows (pixel, k), columns (j, c)).
    h0, h1 = h0[:, :, :, None], h1[:, :, :, None]  # [B,r,w',1,9]
    idx = ratio[:, :, :, None] * centre[..., None]  # [B,r,w',D,9]
    f, frac = index_taps_(idx, h0, h1, inverse, d)
    # Pair row of the taps (f, f+1) of neighbour pixel q: q * (D+3) + f + 1 (padded slice f+1 = depth f).
    q = (rows.t()[:, None, :, None] * w + cols.t()[None, :, None, :]).reshape(nr, nc, K2)  # [r,w',9]
    itype = torch.int32 if pairs.shape[0] < 2**31 - 1 else torch.int64
    base = ((torch.arange(b, device=x.device).view(b, 1, 1, 1) * (h * w) + q) * dpad + 1).to(itype)
    t = f.to(itype).add_(base[:, :, :, None, :])
    v = pairs.index_select(0, t.view(-1))  # [M, 2C]
    g = torch.lerp(v[:, :c], v[:, c:], frac.view(-1, 1))  # [M, C] = [(B,r,w',D), 9*C] row-major
    co = wm.shape[1] // 3
    y = (g.view(-1, K2 * c).to(wm.dtype) @ wm).view(b * nr * nc, d, 3, co)
    # Depth taps t = 0,1,2 read hypotheses k-1, k, k+1 (zero outside).
    out = y[:, :, 1].clone()
    out[:, 1:] += y[:, :-1, 0]
    out[:, :-1] += y[:, 1:, 2]
    return out.view(b, nr, nc, d, co)


_POOL: ThreadPoolExecutor | None = None


def band_workers() -> int:
    """Workers per GoConv3D layer: ``GOMVS_BAND_WORKERS`` when set (an integer >= 1; the thread count
    gives the behaviour before session 8), else torch's thread count, plus one when those threads
    are every core this process may use.

    Why one more: with one other busy process on two cores, our two workers and the busy process are
    three tasks on two cores, and the scheduler leaves them two on one core and one on the other
    (moving a task would not even out the counts); when our two share a core, we get one core of
    the two. Three workers and the busy process are two per core, so we get 1.5. The bands come
    from a shared queue, so a descheduled worker just takes fewer. Measured under the other agents'
    load with one busy process beside it (interleaved fresh processes, 2 -> 3 workers): our CPU time
    over the busy process's 1.28-1.86 -> 2.04-2.47; 1152x864 bf16 wall 74.2 / 48.8 -> 47.8 / 45.4 s;
    640x512 bf16 wall median 13.7 -> 14.1 s (noise), CPU time +0-7 %. With fewer threads than cores
    (a worker process of a parallel run, ``--threads``) it adds none."""
    v = os.environ.get("GOMVS_BAND_WORKERS", "")
    try:
        n = int(v)
    except ValueError:
        n = 0
    if n >= 1:
        return n
    t = torch.get_num_threads()
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity call (macOS)
        cores = os.cpu_count() or t
    return t + 1 if t >= 2 and t >= cores else t


def run_tasks(tasks: list, work) -> None:
    """Run ``work(next_task)`` on :func:`band_workers` workers, each pulling tasks until none are left.

    Why not torch's own threading: a band is a gather, a GEMM and an epilogue, three parallel regions
    whose barriers stall whenever another process holds one of the cores. Here each worker runs whole
    bands single-threaded (the C kernels and torch.mm release the GIL), so a worker that is descheduled
    just takes fewer bands: the threads stay busy on a shared machine.
    """
    global _POOL
    n = min(band_workers(), len(tasks))
    lock = threading.Lock()
    it = iter(tasks)

    def next_task():
        with lock:
            return next(it, None)

    if n <= 1:
        work(next_task)
        return
    if _POOL is None or _POOL._max_workers < n:
        _POOL = ThreadPoolExecutor(max_workers=n, thread_name_prefix="gomvs-gcp")
    inference = torch.is_inference_mode_enabled()

    def worker():
        torch.set_num_threads(1)  # per worker thread: its GEMMs run single-threaded
        with torch.inference_mode(inference), torch.no_grad():
            work(next_task)

    for f in [_POOL.submit(worker) for _ in range(n)]:
        f.result()


def band_driver() -> str:
    """Who runs a float32 layer's bands: ``"c"`` (gcp_kernels.c gcp_layer: the whole layer in one C
    call, bands from a shared counter; the default) or ``"python"`` (``GOMVS_BAND_DRIVER=python``:
    :func:`run_tasks`' workers, one torch.mm per band from Python, the behaviour before session 10).
    Same bits either way."""
    return "python" if os.environ.get("GOMVS_BAND_DRIVER", "c").lower() == "python" else "c"


# Gathered elements per task of a GEMM layer in the C driver: [pixels * D, 9C] within 128K floats
# (512 KB, this CPU's L2), so the gather's rows are still in L2 when the GEMM reads them and the GEMM
# runs at the row count where MKL is fastest. Single-thread torch.mm (AMD EPYC, AVX2), GFLOP/s per CPU
# second at K = 144, N = 96 by row count M: 512: 63, 1024: 59, 2048: 55, 4096: 46, 9216: 38; the
# row bands before gave M = 1820-14563. One budget for every K: at K = 576 (conv6, conv7) 227 rows
# beat 4096 in the whole forward (the U-Nets' GEMM CPU s 1.18 / 1.11 vs 1.30 / 1.29).
TASK_ELEMS = 1 << 17


def gemm_pixels(k: int, d: int) -> int:
    """Output pixels per task of a GEMM layer with K = 9C and D hypotheses (at least one)."""
    return max(1, TASK_ELEMS // k // d)


def _run_layer_c(lib, xm: Tensor, xbf: int, h: int, w: int, d: int, c: int, hyp: Tensor, normal: Tensor, kf,
                 wo: int, stride: int, inverse: bool, band: int, wm: Tensor, gemm: int | None,
                 wd: Tensor | None, wdt: Tensor | None, sc: Tensor | None, sh: Tensor | None, relu: bool,
                 shuffle: bool, res: Tensor | None, out: Tensor, prof: bool) -> list:
    """One layer in one gcp_layer call on :func:`band_workers` OpenMP threads (no Python between
    tasks, so no GIL to take turns on). Its tasks are runs of output pixels: :func:`gemm_pixels`
    each for a GEMM layer, ``band`` rows' worth for a direct one. Returns the profile's [(gather,
    GEMM, epilogue)] CPU seconds, one entry per thread (empty when not profiling)."""
    b = xm.shape[0]
    ho = _out_size(h, stride)
    pix = band * wo if gemm is None else gemm_pixels(9 * c, d)
    tasks = [(i, p0, min(ho * wo, p0 + pix)) for i in range(b) for p0 in range(0, ho * wo, pix)]
    n = max(1, min(band_workers(), len(tasks)))
    ptrs = lambda ts: (ctypes.c_void_p * len(ts))(*[t.data_ptr() for t in ts])  # noqa: E731
    xs = ptrs([xm[i] for i in range(b)])
    geo = ptrs([t for i in range(b) for t in (hyp[i], normal[i])])
    kv = torch.tensor([[k[0][0], k[1][1], k[0][2], k[1][2]] for k in kf], dtype=torch.float32)
    tk = torch.tensor(tasks, dtype=torch.int32)
    outs = ptrs([out[i] for i in range(b)])
    rs = None if res is None else ptrs([res[i] for i in range(b)])
    spent = torch.zeros(n, 3, dtype=torch.float64) if prof else None
    nd = wm.shape[1]
    lib.gcp_layer(xs, int(xbf), h, w, d, c, geo, kv.data_ptr(), wo, stride, int(inverse), tk.data_ptr(), len(tasks),
                  pix, wm.data_ptr(), nd, gemm, _ptr(wd), _ptr(wdt), _ptr(sc), _ptr(sh), int(relu), int(shuffle), rs,
                  outs, n, _ptr(spent))
    return [] if spent is None else [tuple(r) for r in spent.tolist()]


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def native_applies(x: Tensor, weight: Tensor) -> bool:
    """The C kernels run it: CPU, no autograd, float32/bf16, channel counts within the kernels' rows."""
    return (x.device.type == "cpu" and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad))
            and weight.dtype in (torch.float32, torch.bfloat16) and x.shape[1] <= native.MAX_C
            and weight.shape[0] <= native.MAX_CO and 2 <= x.shape[2] <= native.MAX_D and native.lib() is not None)


def gcp_conv_native(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, weight: Tensor, stride: int = 1,
                    inverse: bool = False, max_elems: int | None = None, scale: Tensor | None = None,
                    shift: Tensor | None = None, relu: bool = False, shuffle: bool = False,
                    res: Tensor | None = None, res_inplace: bool = False, label: str | None = None,
                    out: Tensor | None = None) -> Tensor:
    """:func:`gcp_conv_fast` with the gather and the epilogue in C (native/gcp_kernels.c), per band:
    gather [M, 9C] -> GEMM [M, 3 C_out] (torch) -> depth taps, BN affine, ReLU, pixel shuffle
    (``shuffle``: physical output [B,2h',2w',D,C_out/4]) and skip addition (``res``, physical like the
    output) straight into the output. Physical [B,h',w',D,C_out] (or shuffled), float32; the GEMM runs
    in weight's dtype. ``res_inplace``: the sum is written over ``res`` (when it is a contiguous
    float32 tensor), which the caller no longer needs; the U-Net's skips at full resolution are its
    largest volumes, so this saves one of them at the memory peak. ``label``: the layer's name in the
    per-layer profile (profile.layer; with its input's D and size). ``out``: a contiguous float32
    buffer of the output's physical shape to write into (arena.unet_slots; not with an in-place res).
    """
    lib = native.lib()
    b, c, d, h, w = x.shape
    ho, wo = _out_size(h, stride), _out_size(w, stride)
    dt = weight.dtype
    bf = int(dt == torch.bfloat16)
    # [B,h,w,D,C]; a no-op for our own outputs. A bf16 volume is read as it is by a float32 layer
    # (the gather interpolates in float32 either way).
    xm = to_pixel_major(x)
    xm = (xm if xm.dtype in (torch.float32, torch.bfloat16) else xm.to(dt)).contiguous()
    xbf = int(xm.dtype == torch.bfloat16)
    hyp = hyp.to(torch.float32).contiguous()
    normal = normal.to(torch.float32).contiguous()
    kf = K.to(torch.float32).tolist()
    wm = gemm_weight(weight)
    co = wm.shape[1] // 3
    shape = (b, 2 * ho, 2 * wo, d, co // 4) if shuffle else (b, ho, wo, d, co)
    # Volumes stay float32 also for bf16 layers: only the GEMM's operands are bf16. The gather then
    # reads float32 (its fast path), and the U-Net carries no bf16 rounding from layer to layer.
    if res is not None:
        # Each element of res is read once, by the thread that then writes the same element of out.
        if tuple(res.shape) != shape:  # the C kernel reads res[i] through its pointer: never past its end
            raise ValueError(f"gcp_conv_native: skip volume of shape {tuple(res.shape)}, the output is {shape}")
        inplace = res_inplace and res.dtype == torch.float32 and res.is_contiguous()
        res = res.float().contiguous()
    if res is not None and inplace:
        out = res
    elif out is not None:
        # A real check, not an assert (python -O drops those): the C kernel writes through out[i]'s pointer.
        if tuple(out.shape) != shape or out.dtype != torch.float32 or not out.is_contiguous():
            raise ValueError(f"gcp_conv_native: output buffer {tuple(out.shape)} {out.dtype} "
                             f"(contiguous {out.is_contiguous()}), want a contiguous float32 {shape}")
    else:
        out = torch.empty(shape, dtype=torch.float32)
    sc = None if scale is None else scale.float().contiguous()
    sh = None if shift is None else shift.float().contiguous()
    geo = [(hyp[i].data_ptr(), normal[i].data_ptr(), kf[i][0][0], kf[i][1][1], kf[i][0][2], kf[i][1][2])
           for i in range(b)]
    # Thin GEMMs (C = 1: K = 9, or one output channel: N = 3; the U-Net's first and last layers, at
    # full resolution) run at a few GFLOP/s in a BLAS and mostly move the 9C-wide band: the gather
    # multiplies them itself (float32 weights, also for bf16 layers) and writes y directly.
    direct = K2 * c * 3 * co <= 256 and d * K2 * c <= native.MAX_DIRECT
    # Band rows: the gathered band within the budget. A direct layer keeps its products per pixel and
    # writes only its output; its bands are sized as if its 3 C_out-wide y (24 > 9 for C = 1) were
    # written 4x over, i.e. a few rows, so the rows it reads and writes stay in L2.
    budget = FAST_ELEMS if max_elems is None else min(FAST_ELEMS, max_elems)
    width = max(K2 * c, 4 * 3 * co) if direct else K2 * c
    band = max(1, min(ho, budget // max(wo * d * width, 1)))
    tasks = [(i, r0, min(ho, r0 + band)) for i in range(b) for r0 in range(0, ho, band)]
    wd = wdt = None
    if direct:  # zero columns up to a multiple of 16: the kernel's accumulators are 16 wide
        wdt = wm.float().t().contiguous()
        wd = torch.zeros(wm.shape[0], (wm.shape[1] + 15) // 16 * 16)
        wd[:, :wm.shape[1]] = wm
    ydt = torch.float32 if direct else dt

    prof = profile.enabled()
    spent = []  # per band: worker seconds in gather, GEMM, epilogue (profiling only)
    gemm = native.sgemm() if dt == torch.float32 and band_driver() == "c" else None

    def work(next_task) -> None:
        g = None if direct else torch.empty(band * wo * d, K2 * c, dtype=dt)
        y = None if direct else torch.empty(band * wo * d, 3 * co, dtype=ydt)
        clock = time.thread_time if prof else (lambda: 0.0)  # this worker's CPU time
        for i, r0, r1 in iter(next_task, None):
            m = (r1 - r0) * wo * d
            t0 = clock()
            epi = (_ptr(sc), _ptr(sh), int(relu), int(shuffle), None if res is None else res[i].data_ptr(),
                   out[i].data_ptr())
            if direct:  # product and epilogue per pixel inside the gather: y is never written
                lib.gcp_gather(xm[i].data_ptr(), xbf, h, w, d, c, *geo[i], wo, stride, int(inverse), r0, r1,
                               None, 0, 1, wd.data_ptr(), wdt.data_ptr(), 3 * co, *epi)
                t1 = t2 = t3 = clock()
            else:
                lib.gcp_gather(xm[i].data_ptr(), xbf, h, w, d, c, *geo[i], wo, stride, int(inverse), r0, r1,
                               g.data_ptr(), bf, 1, None, None, 0, None, None, 0, 0, None, None)
                t1 = clock()
                torch.mm(g[:m], wm, out=y[:m])
                t2 = clock()
                lib.gcp_epilogue(y.data_ptr(), int(ydt == torch.bfloat16), wo, d, co, r0, r1, *epi, 0, 1)
                t3 = clock()
            if prof:
                spent.append((t1 - t0, t2 - t1, t3 - t2))  # list.append is atomic across threads

    t, tc = time.perf_counter(), time.process_time()
    if gemm is not None or (direct and band_driver() == "c"):
        spent = _run_layer_c(lib, xm, xbf, h, w, d, c, hyp, normal, kf, wo, stride, inverse, band, wm,
                             gemm, wd, wdt, sc, sh, relu, shuffle, res, out, prof)
    else:
        run_tasks(tasks, work)
    if prof:  # the band phase's wall and CPU time, split in proportion to the workers' CPU time in each step
        wall, cpu = time.perf_counter() - t, time.process_time() - tc
        parts = [sum(x[k] for x in spent) for k in range(3)]
        tot = max(sum(parts), 1e-12)
        share = [x / tot for x in parts]
        mtot, esz = b * ho * wo * d, xm.element_size()
        profile.add("gathers", wall * share[0], nbytes=3.0 * mtot * K2 * c * esz, cpu=cpu * share[0])
        # Direct layers: the product and epilogue are inside the gather's time (no FLOPs credited to convs).
        profile.add("convs", wall * share[1], flops=0.0 if direct else 2.0 * mtot * K2 * c * 3 * co,
                    cpu=cpu * share[1])
        # The U-Net's section holds all of it: leave it the epilogue's share only.
        profile.add("regularisation", wall * share[2] - wall, nbytes=mtot * 4 * co * out.element_size(),
                    cpu=cpu * share[2] - cpu)
        profile.layer(f"{label or f'C{c}-{co}'} D{d} {w}x{h}", wall, cpu, cpu * share[0], cpu * share[1],
                      cpu * share[2], 0.0 if direct else 2.0 * mtot * K2 * c * 3 * co)
    return out


def gcp_conv_fast(x: Tensor, hyp: Tensor, normal: Tensor, K: Tensor, weight: Tensor, stride: int = 1,
                  inverse: bool = False, max_elems: int | None = None, scale: Tensor | None = None,
                  shift: Tensor | None = None, relu: bool = False) -> Tensor:
    """GCP + aggregation conv: physical [B, h', w', D, C_out] (use :func:`to_logical` for [B,C_out,D,h',w']).

    x [B,C,D,h,w] any strides and dtype (our pixel-major views copy fastest), hyp [B,D,h,w],
    normal [B,3,h,w], K [B,3,3], weight [C_out, C*9, 3, 1, 1]; the GEMM and the output use the
    weight's dtype. ``max_elems`` caps the band further (None: FAST_ELEMS). Optional epilogue, applied
    per band while it is in cache: ``y * scale + shift`` (per output channel, e.g. an eval-mode
    BatchNorm folded to an affine map), then ReLU.
    """
    b, c, d, h, w = x.shape
    ho, wo = _out_size(h, stride), _out_size(w, stride)
    # The gather and lerp run in float32 even for bf16 volumes: CPU bf16 lerp/strided kernels are
    # slower than float32 ones here, and it keeps the sampled values exact; only the GEMM is bf16.
    pairs, dpad = pair_rows(x, torch.float32)
    geo = layer_geometry(hyp, normal, K, stride)
    wm = gemm_weight(weight)
    budget = FAST_ELEMS if max_elems is None else min(FAST_ELEMS, max_elems)
    band = max(1, min(ho, budget // max(b * wo * d * K2 * c, 1)))
    out = x.new_empty((b, ho, wo, d, wm.shape[1] // 3), dtype=wm.dtype)
    for r0 in range(0, ho, band):
        r1 = min(ho, r0 + band)
        y = _band(x, pairs, dpad, geo, wm, stride, inverse, r0, r1)
        if scale is not None:
            y.mul_(scale.to(y.dtype)).add_(shift.to(y.dtype))
        if relu:
            y.relu_()
        out[:, r0:r1] = y
    return out
