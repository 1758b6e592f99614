"""``datagen show``: pairs from the shards drawn with their ground-truth boxes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datagen.errors import BadInputError
from datagen.io import write_image
from oetr.data.shard_samples import (
    BadSampleError,
    ShardReadError,
    ShardSample,
    SkipLog,
    decode_sample,
    readable_samples,
)
from oetr.data.shard_specs import (
    ShardSpecError,
    is_build_folder,
    is_fsspec_url,
    read_manifest,
    resolve_shards,
    split_shards,
)
from oetr.utils.drawing import draw_box, fit_height

ROW_HEIGHT = 280


def build_shards(out: str | Path, split: str | None = None) -> list[str]:
    """The shards ``out`` names: a build folder's (local or a URL; every split, or ``split``), or shard
    files, patterns or URLs (as :func:`oetr.data.shard_specs.resolve_shards` reads them; no ``split`` then).

    Raises ``BadInputError`` for a bad manifest, shards that are not there, or a store that refuses.
    """
    try:
        if is_build_folder(out):
            splits = [split] if split is not None else sorted(read_manifest(out)["splits"])
            return [url for name in splits for url in split_shards(out, name).urls]
        if split is not None:
            raise BadInputError(out, "--split picks a split of a build folder, not of shard files", "bad-config")
        return resolve_shards(str(out)).urls
    except ShardSpecError as e:
        raise BadInputError(out, str(e).removeprefix(f"{out}: "), "bad-manifest") from e


def default_output(out: str | Path, name: str) -> Path:
    """Where a command writes its picture by default: into a local build folder, else the current folder."""
    return Path(out) / name if not is_fsspec_url(out) and Path(out).is_dir() else Path(name)


def sample_pairs(out: str | Path, n: int, split: str | None = None, seed: int = 0) -> list[ShardSample]:
    """Up to ``n`` decoded samples from random shards of ``out`` (see :func:`build_shards`; depth not decoded).

    Raises ``BadInputError`` without a finished build or shards; bad samples and broken shards are
    logged, counted and skipped.
    """
    shards = build_shards(out, split)
    if not shards:
        raise BadInputError(out, f"no shards{f' in split {split!r}' if split else ''}", "no-shards")
    rng = np.random.default_rng(seed)
    skips = SkipLog(str(out))
    samples = []
    for raw in readable_samples((str(url) for url in rng.permutation(shards)), skips):
        samples.append(raw)
        if len(samples) >= 4 * n:
            break
    picked = [samples[k] for k in sorted(rng.choice(len(samples), size=min(n, len(samples)), replace=False))]
    decoded = []
    for sample in picked:
        try:
            decoded.append(decode_sample(sample, depth=False))
        except BadSampleError as e:
            skips.skip(e.reason, str(e))
    return decoded


def draw_pair(sample: ShardSample, height: int = ROW_HEIGHT) -> np.ndarray:
    """One row: both images scaled to ``height``, boxes in green, overlaps and scale ratio on top."""
    tiles = []
    r = sample.record
    for image, box, overlap in zip(sample.images, (r.box0, r.box1), (r.overlap0, r.overlap1), strict=True):
        tile, s = fit_height(image, height)
        draw_box(tile, box, (0, 255, 0), s)
        cv2.putText(
            tile,
            f"overlap {overlap:.2f}",
            (6, height - 8),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )
        tiles.append(tile)
    row = np.concatenate([tiles[0], np.zeros((height, 6, 3), np.uint8), tiles[1]], axis=1)
    label = f"{r.key}  scale ratio {r.scale_ratio:.2f}  ({r.gt})"
    cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return row


def show(
    out: str | Path, n: int = 8, split: str | None = None, seed: int = 0, path: str | Path | None = None
) -> tuple[Path, int]:
    """Draw ``n`` pairs of ``out`` (a build folder, local or a URL, or shards: :func:`build_shards`) into one
    PNG (default ``out/show.png`` for a local build folder, else ``show.png`` here); returns its path and
    the number of pairs drawn (fewer than ``n`` when the shards hold fewer, or some are skipped)."""
    if n < 1:
        raise BadInputError(out, f"--n must be at least 1, got {n}", "bad-config")
    try:
        rows = [draw_pair(s) for s in sample_pairs(out, n, split, seed)]
    except ShardReadError as e:
        raise BadInputError(out, str(e), "unreadable-shards") from e
    if not rows:
        raise BadInputError(out, f"no pairs in the shards{f' of split {split!r}' if split else ''}", "no-pairs")
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    path = Path(path) if path else default_output(out, "show.png")
    write_image(path, sheet)
    return path, len(rows)
