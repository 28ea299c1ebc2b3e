"""The run report `WS/report.html` (a shared foundation, not a stage: it only reads manifests and files).

- :mod:`.page`: ``write(ws) -> Path``, the page;
- :mod:`.collect`: what it shows (stage states, views, eval reports) and ``record_command``
  (WS/history.jsonl);
- :mod:`.topview`: the top view of cameras and sparse points.
"""

from .collect import record_command
from .page import build, write

__all__ = ["build", "record_command", "write"]
