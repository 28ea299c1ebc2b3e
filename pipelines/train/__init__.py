"""`gomvs train`: train or fine-tune the GoMVS network on DTU, BlendedMVS or synthetic scenes.

- :mod:`.datasets`: raw samples from the DTU training layout, BlendedMVS, synthetic scenes.
- :mod:`.augment`: raw sample -> network input (scale/crop, colour jitter, per-stage pyramids).
- :mod:`.loss`: the release's per-stage cross-entropy and depth metrics.
- :mod:`.config`: TrainConf and the release's per-dataset presets.
- :mod:`.loaders`, :mod:`.checkpoints`, :mod:`.trainer`: sampling, checkpoints, the loop.
"""

from __future__ import annotations

from .config import PRESETS, TrainConf


def run(conf: TrainConf, train_set=None, val_set=None) -> dict:
    """Train per ``conf``; writes checkpoints and ``train_record.json`` to ``conf.out``; returns the record."""
    from .trainer import train

    return train(conf, train_set, val_set)


__all__ = ["PRESETS", "TrainConf", "run"]
