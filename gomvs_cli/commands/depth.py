"""`gomvs depth`: per-view depth and confidence maps (GoMVS network or the training-free method)."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.errors import GomvsError

from .common import (
    force_option,
    method_option,
    open_workspace,
    parallel_conf,
    parallel_options,
    parse_method_options,
    parse_views,
    verify_option,
    workspace_option,
)


def _numbers(spec: str, kind, what: str) -> tuple:
    try:
        vals = tuple(kind(v) for v in spec.split(","))
    except ValueError:
        raise GomvsError(f"--{what} '{spec}': expected three comma-separated numbers") from None
    if len(vals) != 3:
        raise GomvsError(f"--{what} '{spec}': expected three values (one per stage), got {len(vals)}")
    return vals


def _size(spec: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in spec.lower().split("x"))
    except ValueError:
        raise GomvsError(f"--max-size '{spec}': expected WxH, e.g. 1152x864") from None
    return w, h


@click.command("depth")
@workspace_option
@click.option("--weights", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="GoMVS checkpoint ({'model': state_dict}, the authors' format). Without it the "
                   "training-free method runs.")
@click.option("--method", type=click.Choice(["auto", "gomvs", "classic", "classic-sweep"]), default="auto",
              show_default=True,
              help="gomvs = the network (needs --weights); classic = training-free plane sweep refined by "
                   "multi-view geometric consistency; classic-sweep = the sweep alone (previous default); "
                   "auto = gomvs when --weights is given, else classic.")
@click.option("--views", default=None, help="Reference views to compute, e.g. 0,3,5-8 (default: all).")
@click.option("--num-views", type=int, default=None,
              help="Views per sample: the reference plus N-1 sources from pair.txt (default: 5 for the network; "
                   "for the training-free method 1 + its `sources` option, of which pass 1 sweeps the best few).")
@click.option("--max-size", default="1152x864", show_default=True,
              help="Largest WxH fed to the network; bigger images are downscaled keeping their aspect.")
@click.option("--precision", type=click.Choice(["fp32", "bf16", "fp16"]), default="fp32", show_default=True,
              help="Compute precision: bf16 is several times faster on AMX/AVX512-BF16 CPUs; fp16 needs CUDA.")
@click.option("--device", default="auto", show_default=True, help="auto (CUDA when present), cpu, cuda or cuda:N.")
@click.option("--batch-size", type=int, default=1, show_default=True,
              help="Reference views per forward pass.")
@click.option("--ndepths", default="48,32,8", show_default=True, help="Depth hypotheses per stage.")
@click.option("--interval-ratios", default="4,1,0.5", show_default=True,
              help="Hypothesis spacing per stage in initial intervals (use 4,1,0.25 for BlendedMVS/TNT weights).")
@click.option("--interval-scale", type=float, default=1.0, show_default=True,
              help="Multiplies the cams' depth interval (the official DTU test uses 1.06).")
@click.option("--inverse-depth", is_flag=True,
              help="Hypotheses uniform in inverse depth (GCP index computed in 1/d).")
@click.option("--max-elems", type=int, default=64 * 1024 * 1024, show_default=True,
              help="Memory budget per GCP/warping chunk, in tensor elements (0 = unbounded).")
@method_option
@parallel_options
@force_option
@verify_option
def command(workspace, weights, method, views, num_views, max_size, precision, device, batch_size, ndepths,
            interval_ratios, interval_scale, inverse_depth, max_elems, method_options, workers, threads, ray_address,
            force) -> None:
    """Depth and confidence per view: WS/depth/XXXXXXXX.pfm, WS/confidence/XXXXXXXX.pfm (+ PNG previews)."""
    from pipelines import depth

    conf = depth.DepthConf(
        method=method, weights=str(weights) if weights else None, views=parse_views(views), num_views=num_views,
        max_size=_size(max_size), precision=precision, device=device, batch_size=batch_size,
        ndepths=_numbers(ndepths, int, "ndepths"), interval_ratios=_numbers(interval_ratios, float, "interval-ratios"),
        interval_scale=interval_scale, inverse_depth=inverse_depth, max_elems=max_elems,
        method_options=parse_method_options(method_options), parallel=parallel_conf(workers, threads, ray_address))
    depth.run(open_workspace(workspace), conf, force=force)
