"""Batches for training and validation: ``TrainStream`` (a torch IterableDataset whose batches are a pure
function of seed, position and worker count, so a resumed run sees the same batches) and the
validation / hold-out batches."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..core.errors import InputError
from .sampling import FrameSequence, SampleOptions, Source, collate, draw_sample
from .sources import PosedRGBDSource
from .synth_source import SynthOptions, synth_sequence

#: Scene seeds of the training stream are below 2**31; validation scenes use 2**31 + i (disjoint).
VAL_SEED_BASE = 2**31


# --------------------------------------------------------------------------------------------------
# The stream
# --------------------------------------------------------------------------------------------------
class TrainStream(IterableDataset):
    """Endless stream of training batches (dicts of tensors with a leading batch dimension).

    Batch ``p`` (0-based position in the stream) is a pure function of (``seed``, p, the loader's
    worker count): all its samples share N (uniform in [min_neighbors, max_neighbors]) and a source;
    with W workers, worker lane ``p % W`` cuts ``reuse`` consecutive batches of its lane from one
    synthetic scene. ``start`` skips the first batches without computing them (resume).
    """

    def __init__(
        self,
        sources: Sequence[Source],
        options: SampleOptions,
        batch_size: int,
        seed: int = 0,
        start: int = 0,
        reuse: int = 4,
        weights: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if not sources:
            raise InputError("no training data source")
        self.sources = list(sources)
        self.options = options
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.start = int(start)
        self.reuse = max(1, int(reuse))
        w = np.ones(len(self.sources)) if weights is None else np.asarray(weights, np.float64)
        self.weights = w / w.sum()
        self._caches: list[OrderedDict[Any, FrameSequence]] = [OrderedDict() for _ in self.sources]

    def _sequence(self, si: int, key: Any) -> FrameSequence:
        cache = self._caches[si]
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        seq = self.sources[si].sequence(key)
        cache[key] = seq
        while len(cache) > self.sources[si].cache_size:
            cache.popitem(last=False)
        return seq

    def batch(self, position: int, num_workers: int = 1) -> dict[str, torch.Tensor]:
        """The batch at ``position`` of a stream read by ``num_workers`` loader workers."""
        nw = max(1, num_workers)
        lane, count = position % nw, position // nw
        block = lane + nw * (count // self.reuse)
        rng = np.random.default_rng([self.seed, position, 3])
        si = int(rng.choice(len(self.sources), p=self.weights))
        src = self.sources[si]
        n = int(rng.integers(self.options.min_neighbors, self.options.max_neighbors + 1))
        opt = self.options
        if opt.plane_range is not None:
            opt = replace(opt, num_planes=int(rng.integers(opt.plane_range[0], opt.plane_range[1] + 1)))
        samples: list[dict[str, torch.Tensor]] = []
        failures = 0
        while len(samples) < self.batch_size:
            key = src.key(block, rng, failures)
            s = draw_sample(self._sequence(si, key), n, rng, opt)
            if s is None:
                failures += 1
                if failures > 50:
                    raise InputError(
                        f"{src.name}: no crop with {self.options.min_valid:.0%} valid GT and {n} neighbours "
                        "seeing it after 50 sequences; check the data or lower the neighbour count"
                    )
                continue
            samples.append(s)
        return collate(samples)

    def __iter__(self):  # noqa: ANN204
        info = get_worker_info()
        w, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        if info is not None:
            cv2.setNumThreads(1)
        i = w
        while True:
            yield self.batch(self.start + i, nw)
            i += nw


def holdout_batches(
    root: Path,
    sequence: str,
    options: SampleOptions,
    count: int,
    patch: tuple[int, int] | None = None,
    seed: int = 0,
    wide: bool = False,
) -> list[dict[str, torch.Tensor]]:
    """``count`` fixed single-sample batches from the posed-rgbd ``sequence`` under ``root`` (held out of
    training): no photometric augmentation, the sparse-point range rule only, N cycling through the
    neighbour range. The neighbours are the best N by ``select``'s rules, or with ``wide`` N drawn from
    every frame that passes the overlap rule (as the residual preset trains: far more pixels whose
    true point no neighbour sees, as on the multi-view sets)."""
    import dataclasses

    opt = dataclasses.replace(
        options,
        patch=tuple(patch) if patch else options.patch,
        photometric=False,
        mirror_prob=0.0,
        fixed_range_prob=0.0,
        select_wide_prob=1.0 if wide else 0.0,  # fixed whatever the training draws
        crop_position="uniform",  # (the rule's random draws differ even where the crop is the frame)
    )
    source = PosedRGBDSource(root, opt.image_size, opt, only=[sequence], seed=seed)
    seq = source.sequence(0)
    span = options.max_neighbors - options.min_neighbors + 1
    out = []
    for i in range(count):
        rng = np.random.default_rng([VAL_SEED_BASE, 7, i])
        s = draw_sample(seq, options.min_neighbors + i % span, rng, opt)
        if s is not None:
            out.append(collate([s]))
    if not out:
        raise InputError(f"{root / sequence}: no held-out validation sample could be cut (too little GT?)")
    return out


def validation_batches(
    options: SampleOptions, synth: SynthOptions, count: int, patch: tuple[int, int] | None = None
) -> list[dict[str, torch.Tensor]]:
    """``count`` fixed single-sample validation batches from synthetic scenes with seeds
    ``VAL_SEED_BASE + i`` (never used for training), no photometric augmentation, max disparity
    factor fixed at its mean, N cycling through [min_neighbors, max_neighbors]."""
    import dataclasses

    opt = dataclasses.replace(
        options,
        patch=tuple(patch) if patch else options.patch,
        photometric=False,
        mirror_prob=0.0,
        max_disp_std=0.0,
    )
    out = []
    span = options.max_neighbors - options.min_neighbors + 1
    for i in range(count):
        rng = np.random.default_rng([VAL_SEED_BASE, i])
        n = options.min_neighbors + i % span
        for attempt in range(20):
            seq = synth_sequence(VAL_SEED_BASE + i + attempt * 1000, synth)
            s = draw_sample(seq, n, rng, opt)
            if s is not None:
                out.append(collate([s]))
                break
        else:
            raise InputError("could not build a validation sample; the validation patch may be too large")
    return out
