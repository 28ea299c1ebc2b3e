"""Modules loaded on first use, so that `gomvs --help` and cache hits never pay for torch or OpenCV.

``torch = lazy_import("torch")`` at the top of a stage module reads like a normal import, but the
module only loads (1-3 s for torch) when one of its attributes is first touched, i.e. when the
stage really computes something. A cached rerun touches none, and checks its cache in well under a
second. This is the standard library's :class:`importlib.util.LazyLoader`; when the module is
already loaded, the real module is returned.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_import(name: str) -> ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    parent = name.rpartition(".")[0]
    if parent:
        importlib.import_module(parent)  # a submodule's spec needs its package's __path__
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
