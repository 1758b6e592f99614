"""The LightningDataModule over datagen's webdataset shards: loading, per rank and worker.

Shards are named as :func:`oetr.data.shard_specs.resolve_shards` reads them, samples decoded by
:func:`oetr.data.shard_samples.decode_sample` and made into tensors by
:class:`training.processing.PairProcessor`. Under DDP every rank gets the same number of batches
per epoch (resampled shards, a fixed epoch length), each (seed, epoch, rank, worker) draws its own
reproducible stream, and a corrupt sample is skipped and counted (``batch["skipped"]``), never fatal.
"""

from __future__ import annotations

import itertools
import logging
import math
import random

import lightning.pytorch as pl
import torch
import webdataset as wds
from torch.utils.data import IterableDataset

from oetr.data.shard_samples import BadSampleError, BrokenShard, SkipLog, decode_sample, raw_samples, readable_samples
from oetr.data.shard_specs import resolve_shards
from training.augment import Augmentation
from training.processing import PairProcessor, collate

logger = logging.getLogger("training")


class ShardPairs(IterableDataset):
    """Processed samples from shards, for one rank.

    Training (``epoch_samples`` set): each (seed, epoch, rank, worker) draws shards at random with
    replacement and shuffles samples in a buffer, forever; the loader cuts it to the epoch length.
    Validation: every rank reads every shard in order and keeps the samples ``i % world == rank``,
    padded to the same count with copies marked ``valid = False``.
    """

    def __init__(
        self,
        urls: list[str],
        processor: PairProcessor,
        batch_size: int,
        seed: int,
        rank: int,
        world_size: int,
        train: bool,
        total_samples: int | None = None,
        shuffle_buffer: int = 256,
    ):
        self.urls, self.processor, self.batch_size = urls, processor, batch_size
        self.seed, self.rank, self.world_size, self.train = seed, rank, world_size, train
        self.total_samples, self.shuffle_buffer = total_samples, shuffle_buffer
        self.epoch = 0

    def _worker(self) -> tuple[int, int]:
        info = torch.utils.data.get_worker_info()
        return (info.id, info.num_workers) if info is not None else (0, 1)

    def _raw_samples(self, rng: random.Random, skips: SkipLog):
        """Raw samples of this worker's stream; broken shards go to ``skips``."""
        worker, workers = self._worker()
        if self.train:
            shards = (rng.choice(self.urls) for _ in itertools.count())
            buffer: list = []
            for sample in readable_samples(shards, skips):
                buffer.append(sample)
                if len(buffer) >= self.shuffle_buffer:
                    yield buffer.pop(rng.randrange(len(buffer)))
        else:
            for index, sample in enumerate(readable_samples(self.urls, skips)):
                if index % (self.world_size * workers) == self.rank * workers + worker:
                    yield sample

    def __iter__(self):
        # No cv2.setNumThreads here: in a forked worker of a process whose OpenCV pool has run, it hangs.
        worker, _ = self._worker()
        rng = random.Random(f"{self.seed}-{self.epoch}-{self.rank}-{worker}")
        skips = SkipLog("training shards" if self.train else "validation shards")
        batch, skipped, produced, first = [], 0, 0, None
        for raw in self._raw_samples(rng, skips):
            try:
                processed = self.processor(decode_sample(raw), rng)
            except BadSampleError as e:
                skipped += 1
                skips.skip(e.reason, str(e))
                continue
            skips.good()
            first = first or processed
            batch.append(processed)
            produced += 1
            if len(batch) == self.batch_size:
                yield collate(batch, skipped)
                batch, skipped = [], 0
        if self.train:
            return
        # Pad this rank's share to the common count, so that every rank runs the same batches (a rank
        # without a single usable sample pads with blank placeholders).
        wanted = math.ceil((self.total_samples or 0) / self.world_size)
        while produced < wanted:
            batch.append({**(first or self.processor.placeholder()), "valid": False})
            produced += 1
            if len(batch) == self.batch_size:
                yield collate(batch, skipped)
                batch, skipped = [], 0
        if batch:
            yield collate(batch, skipped)


class ShardDataModule(pl.LightningDataModule):
    """Train/val loaders over datagen shards.

    Args:
        shards: a build folder (uses its manifest), or shard URLs/patterns for both splits.
        val_shards: validation shards when not the build folder's ``val`` split.
        batch_size: samples per batch and rank.
        resize, pad_to: see :class:`PairProcessor` (paper: 1200 and 1216).
        epoch_samples: training samples per epoch over all ranks (default: the manifest's count).
        num_workers: loader processes per rank.
        seed: data seed (shards, shuffling, augmentation).
        augmentation: training augmentations.
        evidence: compute the correspondence evidence in the loader (for the ``lite`` network).
    """

    def __init__(
        self,
        shards: str | list[str],
        val_shards: str | list[str] | None = None,
        batch_size: int = 8,
        resize: int = 1200,
        pad_to: int = 1216,
        epoch_samples: int | None = None,
        num_workers: int = 2,
        seed: int = 0,
        augmentation: Augmentation | None = None,
        shuffle_buffer: int = 256,
        evidence: bool = False,
    ):
        super().__init__()
        self.evidence = evidence
        self.shards, self.val_shards = shards, val_shards
        self.batch_size, self.resize, self.pad_to = batch_size, resize, pad_to
        self.epoch_samples, self.num_workers, self.seed = epoch_samples, num_workers, seed
        self.augmentation = augmentation if augmentation is not None else Augmentation()
        self.shuffle_buffer = shuffle_buffer

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def train_batches_per_rank(self) -> int:
        samples = self.epoch_samples or resolve_shards(self.shards, "train").pairs
        if not samples:
            raise ValueError("set epoch_samples: the training shards have no manifest to count them")
        _, world = self._rank()
        return max(1, math.ceil(samples / (self.batch_size * world)))

    def train_dataloader(self):
        urls = resolve_shards(self.shards, "train").urls
        rank, world = self._rank()
        workers = self.num_workers
        if len(urls) < max(1, workers) * world:
            logger.warning(
                "%d training shard(s) for %d rank(s) x %d worker(s): shards are resampled, so "
                "workers will read the same shards",
                len(urls),
                world,
                workers,
            )
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        dataset = ShardPairs(
            urls,
            PairProcessor(self.resize, self.pad_to, self.augmentation, self.evidence),
            self.batch_size,
            self.seed,
            rank,
            world,
            train=True,
            shuffle_buffer=self.shuffle_buffer,
        )
        dataset.epoch = epoch
        loader = wds.WebLoader(dataset, batch_size=None, num_workers=workers, persistent_workers=False)
        batches = self.train_batches_per_rank()
        # The length tells Lightning the epoch it will get (progress-bar total, estimated_stepping_batches).
        return loader.with_epoch(batches).with_length(batches, silent=True)

    def val_dataloader(self):
        shards = resolve_shards(self.val_shards if self.val_shards is not None else self.shards, "val")
        urls, total = shards.urls, shards.pairs
        rank, world = self._rank()
        if total is None:  # no manifest: count the readable samples (broken shards are skipped later too)
            total = sum(1 for sample in raw_samples(urls) if not isinstance(sample, BrokenShard))
        dataset = ShardPairs(
            urls,
            PairProcessor(self.resize, self.pad_to, evidence=self.evidence),
            self.batch_size,
            self.seed,
            rank,
            world,
            train=False,
            total_samples=total,
        )
        return wds.WebLoader(dataset, batch_size=None, num_workers=min(1, self.num_workers))
