"""Datasets from a TrainConf, and the step-indexed sampler that makes runs resumable and DDP-sharded."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Sampler

from pipelines import log
from pipelines.errors import GomvsError

from . import datasets as ds
from .augment import Augment, TrainingSamples
from .config import TrainConf


def _normal_root(conf: TrainConf) -> Path | None:
    if conf.normals is not None:
        if not Path(conf.normals).is_dir():
            raise GomvsError(f"--normals {conf.normals}: not a folder")
        return Path(conf.normals)
    guess = Path(conf.root) / "normals"
    if guess.is_dir():
        return guess
    log.warn(f"no normal maps ({guess} absent, no --normals): using normals derived from the GT depth")
    return None


def build_datasets(conf: TrainConf):
    """(train raw dataset, val raw dataset or None, shuffle?) for ``conf`` (already resolved)."""
    if conf.data == "synthetic":
        common = dict(views=conf.views, size=conf.size, seed=conf.seed, kind=conf.synth_kind,
                      num_scenes=conf.synth_scenes, normal_noise=conf.normal_noise)
        train = ds.SyntheticScenes(split="train", **common)
        val = ds.SyntheticScenes(split="val", length=conf.val_samples, **common)
        return train, val, False
    if conf.data == "dtu":
        found = ds.dtu_scans(conf.root)
        nroot = _normal_root(conf)  # after the root is known to be a dataset: no warning before an error
        want = [f"scan{i}" for i in ds.DTU_VAL_SCANS]
        train_scans, val_scans = ds.split_scans(found, want, conf.val_scans)
        if conf.scans is not None:
            train_scans = conf.scans
        train = ds.DTUTrain(conf.root, train_scans, conf.views, interval_scale=conf.interval_scale,
                            normal_root=nroot)
        # validation: one light (3, the one the normals were made from) to keep the pass short
        val = ds.DTUTrain(conf.root, val_scans, conf.views, lights=[3], interval_scale=conf.interval_scale,
                          normal_root=nroot) if val_scans else None
    else:
        found, want = ds.blendedmvs_scans(conf.root)
        nroot = _normal_root(conf)
        train_scans, val_scans = ds.split_scans(found, want, conf.val_scans)
        if conf.scans is not None:
            train_scans = conf.scans
        train = ds.BlendedMVSTrain(conf.root, train_scans, conf.views, normal_root=nroot)
        val = ds.BlendedMVSTrain(conf.root, val_scans, conf.views, normal_root=nroot) if val_scans else None
    if not train_scans:
        raise GomvsError(f"{conf.data} dataset at {conf.root}: no training scans left after holding out "
                         f"{val_scans} for validation; pass --val-scans")
    return train, val, True


def augmentation(conf: TrainConf) -> Augment | None:
    aug = Augment(scale=tuple(conf.aug_scale), jitter=conf.aug_jitter, noise=conf.aug_noise)
    return aug if aug.active else None


class StepBatchSampler(Sampler):
    """Yields the micro-batches of optimizer steps ``start..total-1`` for one process.

    Global sample counter g = ((step * accum + a) * world + rank) * batch + k, so the samples of a step
    depend only on the step number: a resumed run continues exactly where the interrupted one was,
    and the ranks of a DDP run see disjoint samples."""

    def __init__(self, start: int, total: int, batch: int, accum: int, world: int = 1, rank: int = 0) -> None:
        self.start, self.total, self.batch, self.accum, self.world, self.rank = start, total, batch, accum, world, rank

    def __len__(self) -> int:
        return max(0, self.total - self.start) * self.accum

    def __iter__(self):
        for step in range(self.start, self.total):
            for a in range(self.accum):
                g0 = ((step * self.accum + a) * self.world + self.rank) * self.batch
                yield list(range(g0, g0 + self.batch))


def make_loader(samples: TrainingSamples, sampler, workers: int, pin: bool) -> DataLoader:
    return DataLoader(samples, batch_sampler=sampler, num_workers=workers, pin_memory=pin,
                      persistent_workers=False, prefetch_factor=4 if workers else None)


def steps_per_epoch(n_samples: int, conf: TrainConf, world: int) -> int:
    return max(1, math.ceil(n_samples / (conf.batch_size * conf.accum * world)))


def to_device(batch: dict, device: torch.device) -> dict:
    """Move every tensor (nested one level, as proj/depth/mask are) to ``device``."""
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=True)
        elif isinstance(v, dict):
            out[k] = {s: t.to(device, non_blocking=True) for s, t in v.items()}
        else:
            out[k] = v
    return out
