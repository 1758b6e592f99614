"""The image pairs ``oetr evaluate`` reads: datagen shards, SuperGlue pairs files, OETR-assets pairs files.

Every input becomes a :class:`~oetr.eval.pair_stream.PairInput`: a stream of :class:`~oetr.eval.pair_stream.Pair`
(ground truth, images checked from their headers and decoded when first read: a pair whose matches
are all cached is never decoded) or :class:`~oetr.eval.pair_stream.Skipped` (a pair that cannot be used: an
unreadable or oversized image, a broken shard sample), with how many pairs to expect and
whether they carry boxes. Shards (:func:`open_shards`) are read with :mod:`oetr.data.shard_samples`;
pairs files (:func:`~oetr.eval.ground_truth_files.open_pairs_file`) with :mod:`oetr.eval.ground_truth_files`.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from oetr.data.images import MAX_PIXELS
from oetr.data.shard_samples import (
    BadSampleError,
    BrokenShard,
    SkipLog,
    decode_images,
    encoded_images,
    raw_samples,
    sample_key,
    sample_record,
)
from oetr.data.shard_specs import ShardSpecError, resolve_shards
from oetr.eval.cache import encoded_digest
from oetr.eval.ground_truth_files import open_pairs_file
from oetr.eval.pair_stream import (
    BAD_SAMPLE,
    UNREADABLE_IMAGE,
    UNREADABLE_SHARD,
    EncodedImages,
    InputError,
    Pair,
    PairInput,
    Skipped,
    UndecodableError,
)

__all__ = [
    "BAD_SAMPLE",
    "UNREADABLE_IMAGE",
    "UNREADABLE_SHARD",
    "InputError",
    "Pair",
    "PairInput",
    "Skipped",
    "open_pairs_file",
    "open_shards",
    "shard_pair",
]


def shard_pair(sample: dict, max_pixels: int = MAX_PIXELS, skips: SkipLog | None = None) -> Pair | Skipped:
    """A raw webdataset sample (field name -> bytes) -> :class:`Pair`, its images decoded when first read
    (checked from their headers here), or :class:`Skipped` (:data:`BAD_SAMPLE`). Images that do not decode
    then go to ``skips`` too, as those refused here go through the reader's."""
    key = sample_key(sample)
    try:
        r = sample_record(sample)
        encoded = encoded_images(sample, r, max_pixels)
    except BadSampleError as e:
        return Skipped(e.key, BAD_SAMPLE, str(e))
    boxes = np.array(r.box0, np.float64), np.array(r.box1, np.float64)
    digest = encoded_digest((encoded[0], 0), (encoded[1], 0))
    images = EncodedImages(
        (tuple(r.size0), tuple(r.size1)), digest, partial(_decode, key, r, encoded, max_pixels, skips)
    )
    return Pair.encoded(r.key, r.image0, r.image1, images, r.geometry, *boxes)


def _decode(key: str, record, encoded: tuple[bytes, bytes], max_pixels: int, skips: SkipLog | None):
    try:
        return decode_images(key, record, encoded, max_pixels)
    except BadSampleError as e:
        if skips is not None:
            skips.skip(BAD_SAMPLE, str(e))
        raise UndecodableError(Skipped(e.key, BAD_SAMPLE, str(e))) from e


def open_shards(spec: str | Path, split: str = "val", max_pixels: int = MAX_PIXELS) -> PairInput:
    """The pairs of datagen shards (see :func:`oetr.data.shard_specs.resolve_shards` for ``spec``), in
    shard order; local files only.

    A shard that breaks while being read ends with a :class:`Skipped` (:data:`UNREADABLE_SHARD`,
    keyed by the shard) after the samples read before the break; a bad sample is skipped alone.

    Raises:
        InputError: ``spec`` names no usable shards.
    """
    try:
        shards = resolve_shards(str(spec), split)
    except ShardSpecError as e:
        raise InputError(str(e)) from e

    def read() -> Iterator[Pair | Skipped]:
        skips = SkipLog(str(spec))  # stops a run over shards that yield nothing usable
        for sample in raw_samples(shards.urls):
            if isinstance(sample, BrokenShard):
                item = Skipped(Path(sample.url).name, UNREADABLE_SHARD, sample.message)
            else:
                item = shard_pair(sample, max_pixels, skips)
            if isinstance(item, Skipped):
                skips.skip(item.reason, item.message)
            else:
                skips.good()
            yield item

    where = f"{spec} ({split} split)" if Path(spec).is_dir() else str(spec)
    return PairInput(f"{where}: {len(shards.urls)} shard(s)", read(), shards.pairs, has_boxes=True)
