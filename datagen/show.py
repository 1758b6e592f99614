"""``datagen show``: pairs from the shards drawn with their ground-truth boxes."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import webdataset as wds

from datagen.errors import BadInputError
from datagen.io import write_image
from datagen.schema import IMAGE_FIELDS, META_FIELD
from oetr.drawing import draw_box, fit_height

ROW_HEIGHT = 280


def read_manifest(out: Path) -> dict:
    path = out / "manifest.json"
    if not path.is_file():
        raise BadInputError(
            out, "not a finished datagen build (no manifest.json); run `datagen build` first", "no-manifest"
        )
    return json.loads(path.read_text())


def sample_pairs(out: Path, n: int, split: str | None = None, seed: int = 0) -> list[dict]:
    """Up to ``n`` decoded samples (``meta``, ``image0``, ``image1`` RGB) from random shards."""
    manifest = read_manifest(out)
    shards = [s for name, info in sorted(manifest["splits"].items()) if split in (None, name) for s in info["shards"]]
    if not shards:
        raise BadInputError(out, f"no shards{f' in split {split!r}' if split else ''}", "no-shards")
    rng = np.random.default_rng(seed)
    samples = []
    for shard in rng.permutation(shards):
        for sample in wds.WebDataset(str(out / shard), shardshuffle=False, empty_check=False):
            samples.append(sample)
            if len(samples) >= 4 * n:
                break
        if len(samples) >= 4 * n:
            break
    picked = [samples[k] for k in sorted(rng.choice(len(samples), size=min(n, len(samples)), replace=False))]
    decoded = []
    for sample in picked:
        images = [cv2.imdecode(np.frombuffer(sample[f], np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for f in IMAGE_FIELDS]
        decoded.append({"meta": json.loads(sample[META_FIELD]), "image0": images[0], "image1": images[1]})
    return decoded


def draw_pair(meta: dict, image0: np.ndarray, image1: np.ndarray, height: int = ROW_HEIGHT) -> np.ndarray:
    """One row: both images scaled to ``height``, boxes in green, overlaps and scale ratio on top."""
    tiles = []
    for image, box, overlap in ((image0, meta["box0"], meta["overlap0"]), (image1, meta["box1"], meta["overlap1"])):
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
    label = f"{meta['key']}  scale ratio {meta['scale_ratio']:.2f}  ({meta['gt']})"
    cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return row


def show(out: str | Path, n: int = 8, split: str | None = None, seed: int = 0, path: str | Path | None = None) -> Path:
    """Draw ``n`` pairs of the build ``out`` into one PNG (default ``out/show.png``); returns its path."""
    out = Path(out)
    if n < 1:
        raise BadInputError(out, f"--n must be at least 1, got {n}", "bad-config")
    rows = [draw_pair(s["meta"], s["image0"], s["image1"]) for s in sample_pairs(out, n, split, seed)]
    if not rows:
        raise BadInputError(out, f"no pairs in the shards{f' of split {split!r}' if split else ''}", "no-pairs")
    width = max(r.shape[1] for r in rows)
    sheet = np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
    path = Path(path) if path else out / "show.png"
    write_image(path, sheet)
    return path
