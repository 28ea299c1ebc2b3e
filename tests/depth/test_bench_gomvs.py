"""benchmarks/bench_gomvs.py end to end at a tiny size: its table, and nothing left behind in TMPDIR."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_bench_gomvs_prints_its_table_and_removes_its_temporary_files(tmp_path):
    env = dict(os.environ, TMPDIR=str(tmp_path), PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_gomvs.py"), "--sizes", "64x64",
                        "--configs", "fp32", "--repeat", "1", "--views", "3"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("| 64x64 | fp32 |")]
    assert len(rows) == 1, p.stdout
    wall, cpu = float(rows[0].split("|")[3]), float(rows[0].split("|")[4])
    assert wall > 0 and cpu > 0
    assert "per-part profile" in p.stdout and "- 64x64 fp32: feature" in p.stdout
    if Path("/proc/self/task").exists():  # where the threads' time went (schedstat)
        on = float(p.stdout.split("threads on a CPU ")[1].split()[0])
        # The threads' on-CPU time is the forward's CPU time, whatever the load (printed rounded).
        assert abs(on * wall - cpu) <= 0.1 * cpu + 0.01 * wall + 0.02, (on, wall, cpu)
    assert list(tmp_path.iterdir()) == []  # its depth maps went with it
