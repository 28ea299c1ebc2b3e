"""The thin click CLI: parse options, build the stage config, call ``pipelines.<stage>.run``."""

import os

# Set before torch loads OpenMP (libgomp). The banded GCP path runs thousands of short parallel
# regions; OpenMP's default spin-wait (300k spins) made a 640x512 forward pass 7x slower whenever
# another process held a core (55 s vs 7.6 s per view). Spinning 10k times, then sleeping, keeps the
# idle speed (7.55 s) and cuts the contended case to 18-20 s; OMP_WAIT_POLICY=PASSIVE is better
# still on a busy machine (12 s) but costs 1.4x when idle. No effect on results.
os.environ.setdefault("GOMP_SPINCOUNT", "10000")
