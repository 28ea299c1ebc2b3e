"""`gomvs synth`: render a synthetic scene with exact ground truth (MVSNet layout + gt/)."""

from __future__ import annotations

from pathlib import Path

import click

from pipelines.synth.geometry import KINDS
from pipelines.synth.look import LOOKS


@click.command("synth")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--kind", default="object", show_default=True, metavar="|".join(KINDS),
              help="Scene type: object (primitives on a table), street (ground and facades), room (inside).")
@click.option("--views", type=int, default=16, show_default=True, help="Number of views (at least 2).")
@click.option("--size", type=int, nargs=2, default=(640, 480), show_default=True, metavar="W H",
              help="Image width and height in pixels.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed: a new seed gives new geometry, textures, lighting and cameras.")
@click.option("--textureless", is_flag=True,
              help="Give one large surface a flat colour (mask in gt/textureless/) to test low confidence.")
@click.option("--points", type=int, default=200_000, show_default=True,
              help="Number of GT surface samples written to gt/points.ply.")
@click.option("--noise", "noise", type=float, default=0.0, show_default=True,
              help="Gaussian image noise, standard deviation in 8-bit grey levels.")
@click.option("--path", "path", default="orbit", show_default=True, metavar="orbit|forward[:KEY=V,...]",
              help="Camera path: orbit (around / along the scene) or forward (a hand-held video walking "
                   "towards it); forward:travel=0.5,turn=30,pan=20,dist=2 sets its speed, curve, gaze sweep "
                   "and distance.")
@click.option("--look", "look", default="plain", show_default=True, metavar="|".join(LOOKS),
              help="How it looks: albedo, pattern, exposure between views (dark, lowcontrast, "
                   "stripes, walls, exposure, hard), and a real camera with glossy materials (photo, "
                   "hard-photo: highlights, lens blur, vignetting, sensor noise, JPEG).")
def command(out: Path, kind: str, views: int, size: tuple[int, int], seed: int, textureless: bool,
            points: int, noise: float, path: str, look: str) -> None:
    """Render a synthetic scene into OUT: images/, cams/, pair.txt and exact GT in gt/.

    \b
    Example:  gomvs synth scenes/obj --kind object --views 16 --size 640 480 --seed 3
    Then:     gomvs import scenes/obj -w ws   (or run the later stages on it directly)
    """
    from pipelines.errors import GomvsError
    from pipelines.synth import render_scene

    if kind not in KINDS:
        raise GomvsError(f"--kind {kind}: unknown scene kind; choose one of {', '.join(KINDS)}")
    if points < 1:
        raise GomvsError(f"--points {points}: must be at least 1")
    if noise < 0:
        raise GomvsError(f"--noise {noise}: must be >= 0")
    render_scene(out, kind=kind, views=views, size=size, seed=seed, textureless=textureless,
                 points=points, noise_sigma=noise, path=path, look=look)
