"""Cameras from a forward-moving video (issue 14.5): focal length and depth scale of `gomvs sfm`
without known intrinsics, on synthetic walks whose truth is known and on the HoloLens video.

    python benchmarks/bench_video.py [--keep DIR] [--cases straight curved ...] [--matcher sequential
    exhaustive]
                                     [--code /work/main --code .]

Each case renders a synthetic forward walk (``gomvs synth --path forward:...``; 12 frames at
400x300 unless --views/--size say otherwise) or takes ../shared/data/hololens-office-video (20 real
frames with sensor depth), runs ``gomvs sfm`` in a fresh process (synthetic: --matcher sequential
--overlap 5 unless --matcher says otherwise; HoloLens: the default matcher) and prints per case:

- f ratio: SfM's focal length / the true one;
- depth: after a similarity alignment (Umeyama, with scale) of SfM's camera centres on the true
  ones, each view's median of (aligned SfM depth of a sparse point / true depth at the pixel where
  that view observed it): the scale of the depth maps MVS will make. Median over views, and the
  lowest and highest view (a spread means the scale drifts along the sequence);
- depth (GT K): the older measure (the aligned point projected with the TRUE camera and compared
  with the true depth there), which mixes a focal error into where it looks;
- reprojection error, parallax (median widest ray angle), the focal start mapping kept, and the
  f ratio and error of the model mapping reached from COLMAP's own start (what the code before
  the focal starts kept; its depth is not measured, the model is not kept), and every start's
  f ratio and error ("calibrated": the self-calibrated start, held during mapping), and whether the
  starts stopped early, ran on every k-th frame, or the principal-point escape step was kept; "!"
  marks a degenerate model (a focal length no camera has or the image pairs contradict, or no
  point: never chosen), "[N fr]" one that registered only N frames, "at 16 deg"
  the first round of starts when the starts ran again at a 2-deg first pair; on "hololens-K" (the
  recorded K given) the starts' focal lengths while they looked for a structure ("free"); "WARNED"
  where SfM warned that the images do not fix the focal length (too few pairs with a fundamental
  matrix: :func:`pipelines.cameras.mapping.unreliable_focal`).

``--code DIR`` (repeatable) runs the command with another checkout's code on the same frames, so
before and after are one invocation. ``--repeat N`` runs each case N times (fresh workspaces) and ends
with one line per case and code: how many runs, how many distinct cameras (a digest of WS/cams, last
column "cams"; SfM is repeatable when it is 1) and how many runs had a view's depth over 10 % off. Scenes are
rendered once (by this checkout) and kept in --keep.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipelines import log  # noqa: E402
from pipelines.io import read_cam, read_pfm  # noqa: E402
from tests.cameras.test_video import depth_scale  # noqa: E402  (the measure the tests assert)

HOLO = Path(__file__).resolve().parents[2] / "shared" / "data" / "hololens-office-video"
# held out: not looked at while the escape step was built
# held out (the degenerate-model rule was built on it)
CASES = {  # name: (scene kind, camera path, seed)
    "straight": ("object", "forward", 1),
    "straight-s2": ("object", "forward", 2),
    "straight-s3": ("object", "forward", 3),
    "slow": ("object", "forward:travel=0.08", 1),
    "slow-s2": ("object", "forward:travel=0.08", 2),
    "slow-street": ("street", "forward:travel=0.1", 3),
    # held out: not looked at while the degenerate-model rule was built (wv14)
    "slow-street-s4": ("street", "forward:travel=0.1", 4),
    "slow-room-s5": ("room", "forward:travel=0.1", 5),
    "curved-street-s6": ("street", "forward:turn=30", 6),
    "slow-pan-s7": ("object", "forward:travel=0.12,pan=15", 7),
    # held out: fresh seeds for pp14's rules (the unreliable-focal warning, the refined given camera)
    "slow-room-s8": ("room", "forward:travel=0.1", 8),
    "street-s9": ("street", "forward", 9),
    "slow-pan-s10": ("object", "forward:travel=0.12,pan=15", 10),
    "curved-room-s11": ("room", "forward:turn=30", 11),
    "straight-s12": ("object", "forward", 12),
    # held out: fresh seeds for sf14's rules (repeatable SfM, the warning only where a rival focal length
    # explains the images nearly as well)
    "slow-s13": ("object", "forward:travel=0.08", 13),
    "slow-street-s14": ("street", "forward:travel=0.1", 14),
    "slow-pan-s15": ("object", "forward:travel=0.12,pan=15", 15),
    "slow-room-s16": ("room", "forward:travel=0.1", 16),
    "fast": ("object", "forward:travel=0.5", 1),
    "curved": ("object", "forward:turn=45", 1),
    "pan": ("object", "forward:pan=25", 1),
    "far": ("object", "forward:dist=2", 1),
    "street": ("street", "forward", 1),
    "room": ("room", "forward", 1),
    "hololens": None,
    "hololens-K": None,  # the same video with its recorded K given (--intrinsics): a known, held camera
    "hololens-K-refined": None,  # the recorded K as a start, its focal length refined (--refine-intrinsics)
}


def gt_depth_loader(scene: Path):
    if (scene / "gt_depth").is_dir():  # the HoloLens sensor: 16-bit PNG in mm, 0 = none
        return lambda stem: cv2.imread(str(scene / "gt_depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
    return lambda stem: read_pfm(scene / "gt" / "depth" / f"{stem}.pfm")


def cams_digest(ws: Path) -> str:
    """8 hex digits of the workspace's camera files: equal runs, equal digests."""
    h = hashlib.sha1()
    for p in sorted((ws / "cams").iterdir()):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()[:8]


def run_sfm(code: Path, images: Path, ws: Path, extra: list[str], threads: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(code)}
    cmd = [sys.executable, "-c", "from gomvs_cli.main import cli; cli()", "-q", "sfm", str(images), "-w",
           str(ws), "--threads", str(threads), *extra]
    t0 = time.perf_counter()
    # cwd: "-c" puts it first on sys.path
    r = subprocess.run(cmd, env=env, cwd=code, capture_output=True, text=True)
    if r.returncode:  # a row that says so; the other cases still run
        raise RuntimeError((r.stdout + r.stderr).strip().splitlines()[-1][:160])
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--code", type=Path, action="append",
                    help="checkout(s) whose code runs gomvs sfm (default: this one)")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--size", type=int, nargs=2, default=[400, 300])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="keep scenes and workspaces here (scenes are reused)")
    ap.add_argument("--matcher", nargs="+", default=["sequential"], help="synthetic cases: matcher(s) to run")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per case and code (repeatability: the cams column)")
    args = ap.parse_args()
    codes = [c.resolve() for c in (args.code or [Path(__file__).resolve().parents[1]])]
    log.setup(quiet=True)
    from pipelines.synth import render_scene

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_video-"))
    print(f"load average before: {open('/proc/loadavg').read().split()[:3]}, sfm --threads {args.threads}")
    head = ("case", "path", "matcher", "code", "reg", "f ratio", "depth med", "depth lo-hi", "depth (GT K)",
            "reproj px", "parallax deg", "start kept", "COLMAP start: f ratio, px", "sfm s",
            "every start: f ratio/px", "cams")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    tally: dict = {}
    for name in args.cases:
        if CASES[name] is None:
            if not HOLO.is_dir():
                print(f"{name} | skipped: {HOLO} absent")
                continue
            scene, runs, path = HOLO, {"auto": []}, "real, 20 frames 540x360"
            if name.startswith("hololens-K"):
                K = read_cam(HOLO / "cams" / "00000000_cam.txt").K
                refine = ["--refine-intrinsics"] if name == "hololens-K-refined" else []
                runs = {"auto": ["--intrinsics", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", *refine]}
                path += ", recorded K" + (" refined" if refine else "")
        else:
            kind, path, seed = CASES[name]
            scene = root / f"scene-{name}"
            if not (scene / "gt" / "scene.json").exists():
                render_scene(scene, kind=kind, views=args.views, size=tuple(args.size), seed=seed, path=path,
                             points=1000)
            runs = {m: ["--matcher", m, *(["--overlap", "5"] if m == "sequential" else [])]
                    for m in args.matcher}
            path = f"{kind} {path} s{seed}"
        for matcher, extra in runs.items():
            for code, rep in ((c, r) for c in codes for r in range(args.repeat)):
                ws = root / f"ws-{name}-{matcher}-{code.name}" / (f"run{rep}" if args.repeat > 1 else "")
                try:
                    seconds = run_sfm(code, scene / "images", ws, [*extra, "--force"], args.threads)
                except RuntimeError as e:
                    print(" | ".join([name, path, matcher, code.name, f"sfm failed: {e}"]), flush=True)
                    tally.setdefault((name, matcher, code.name), []).append(("failed", True))
                    continue
                m = depth_scale(ws, scene, gt_depth_loader(scene))
                v = m["views"][np.isfinite(m["views"])]
                manifest = json.loads((ws / "sfm" / "manifest.json").read_text())
                mapping = manifest.get("steps", {}).get("mapping", {})
                starts = mapping.get("focal_starts") or {}
                # the model the mapper reached from COLMAP's own start ("none": no model, the other
                # starts ran)
                first = next((t for t in starts.get("tried") or []
                              if t["start"] in ("colmap", "given, held", "given")), None)
                colmap = (("none" if starts else "-") if first is None
                          else f"{first['focal'] * m['max_side'] / m['f_true']:.3f}, {first['error']:.3f}")
                # "!": degenerate, never chosen
                def show(t, r=m["max_side"] / m["f_true"], n=mapping.get("images", 0)):
                    return (f"{t['start']}:{t['focal'] * r:.3f}/{t['error']:.3f}"
                            + ("!" if "implausible" in t else "")
                            + (f"[{t['registered']} fr]" if t["registered"] < n else "")
                            + (f"(free {t['focal_free'] * r:.3f})" if "focal_free" in t else ""))

                every = " ".join(show(t) for t in starts.get("tried") or [])
                if starts.get("tried_at_16_deg") is not None:  # the first round, before the 2-deg first pair
                    every = (f"at 16 deg: {' '.join(show(t) for t in starts['tried_at_16_deg'])}; "
                             f"at 2 deg: {every}")
                if starts.get("stopped_early"):  # COLMAP's and the calibrated start agreed: no free starts
                    every += " (stopped early)"
                if (starts.get("principal_point_escape") or {}).get("kept"):  # left a wrong model
                    esc = starts["principal_point_escape"]
                    every += (f" (principal-point escape kept: {esc['error_held']:.3f} -> "
                              f"{esc['error_after']:.3f} px)")
                if starts.get("unreliable"):  # SfM warned: the images do not fix the focal length
                    every += " (WARNED: focal unreliable)"
                # no pair has a fundamental matrix, but the starts' rivals lost
                elif starts.get("focal_decided"):
                    every += f" (not warned: {starts['focal_decided']})"
                if "all_images" in starts:  # the starts mapped every k-th frame; the winner then all of them
                    every += f" (starts on {starts['start_images']} frames)"
                print(" | ".join([name, path, matcher, code.name, f"{len(m['views'])}", f"{m['f_ratio']:.3f}",
                                  f"{np.median(v):.3f}", f"{v.min():.3f}-{v.max():.3f}",
                                  f"{np.nanmedian(m['depth_gt_k']):.3f}", f"{m['error']:.3f}",
                                  f"{starts.get('parallax_deg', '-')}", f"{starts.get('chosen', '-')}",
                                  colmap, f"{seconds:.0f}", every or "-", cams_digest(ws)]), flush=True)
                tally.setdefault((name, matcher, code.name), []).append(
                    (cams_digest(ws),
                     bool(np.any(np.abs(v - 1) > 0.1))
                     or mapping.get("registered", 0) < mapping.get("images", 0)))
    for (name, matcher, code), got in tally.items():
        print(f"{name} {matcher} {code}: {len(got)} runs, {len({g[0] for g in got})} distinct cameras, "
              f"{sum(g[1] for g in got)} wrong (a view's depth over 10 % off, a frame left out, or failed)")
    print(f"load average after: {open('/proc/loadavg').read().split()[:3]}")


if __name__ == "__main__":
    main()
