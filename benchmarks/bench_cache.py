"""What a cache hit costs now that it checks every output file (issue #13 case 3).

    python benchmarks/bench_cache.py                 # 8 views, 5 repeats
    python benchmarks/bench_cache.py --views 24 --repeats 7

Rows:
- a fully cached `gomvs reconstruct` (in process: our own work, not the interpreter's start or
  torch's import), with the manifests' file records (each output stat-ed, this version) and with
  them stripped (the old check: output folders exist), median over repeats and their ratio;
- the same with --verify (every output's sha1);
- Workspace.damage() alone on a stage with many recorded files (10 per view, like depth), to see
  how the stat check grows with the number of views.
Timings on a shared machine are noisy: the load average is printed beside them; read ratios.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines import log  # noqa: E402
from pipelines import reconstruct as rc  # noqa: E402
from pipelines.depth import DepthConf  # noqa: E402
from pipelines.fusion import make_conf  # noqa: E402
from pipelines.synth import render_scene  # noqa: E402
from pipelines.workspace import Workspace  # noqa: E402


def conf() -> rc.ReconstructConf:
    return rc.ReconstructConf(depth=DepthConf(max_size=(160, 120)), fuse=make_conf("default", device="auto"))


def cached_seconds(scene: Path, ws: Path, repeats: int, verify: bool = False) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = rc.run(Workspace(ws, verify=verify), scene, conf())
        times.append(time.perf_counter() - t)
        assert not any(r.ran for r in out.values()), "expected a full cache hit"
    return statistics.median(times)


def strip_records(ws: Path) -> None:
    for m in ws.glob("*/manifest.json"):
        d = json.loads(m.read_text())
        d.pop("files", None)
        m.write_text(json.dumps(d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--files", default="500,5000", help="recorded files for the damage() rows")
    args = ap.parse_args()
    log.setup(quiet=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = render_scene(tmp / "scene", kind="object", views=args.views, size=(160, 120), seed=7,
                             points=4000)
        ws = tmp / "ws"
        rc.run(Workspace(ws), scene, conf())
        n_files = sum(len(json.loads(m.read_text()).get("files", {})) for m in ws.glob("*/manifest.json"))
        new = cached_seconds(scene, ws, args.repeats)
        ver = cached_seconds(scene, ws, args.repeats, verify=True)
        old_ws = tmp / "old"
        shutil.copytree(ws, old_ws)
        strip_records(old_ws)
        old = cached_seconds(scene, old_ws, args.repeats)
        load = Path("/proc/loadavg").read_text().split()[:3]
        print(f"load average {' '.join(load)}; {args.views} views, {n_files} recorded output files")
        print(f"cached reconstruct, folders exist (old)   : median {old * 1000:7.1f} ms")
        print(f"cached reconstruct, stat every file (new) : median {new * 1000:7.1f} ms  "
              f"({new / old:.2f}x old)")
        print(f"cached reconstruct, --verify (sha1 all)   : median {ver * 1000:7.1f} ms  "
              f"({ver / old:.2f}x old)")
        for n in (int(x) for x in args.files.split(",")):
            big = tmp / f"big{n}"
            w = Workspace(big)
            run = w.begin("depth", {"bench": n}, {}, views=list(range(n // 10)))
            for i in range(n):
                run.out("depth", f"{i // 10:08d}_{i % 10}.pfm").write_bytes(b"x" * 1024)
            run.commit()
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                assert w.damage("depth") == {}
                times.append(time.perf_counter() - t)
            print(f"Workspace.damage(), {n:5d} files ({n // 10} views): median "
                  f"{statistics.median(times) * 1000:7.1f} ms")


if __name__ == "__main__":
    main()
