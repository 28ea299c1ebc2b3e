"""The thin click CLI: parse options, build the stage config, call ``pipelines.<stage>.run``."""

import os

# Set before torch loads OpenMP: the banded GCP path runs thousands of short parallel regions, and
# busy-waiting OpenMP threads made it ~20x slower whenever another process held a core. No effect
# on results.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
