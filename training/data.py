"""The LightningDataModule over datagen's webdataset shards.

A sample becomes: both images resized with the aspect ratio kept (long side ``resize``) and padded
to a fixed square ``pad_to`` (with padding masks), their ground-truth boxes in those pixels, and
(for training) augmentations: random crops, which change the overlap and its scale ratio, with the
boxes of *both* images recomputed exactly from the depth stored in the shard; mirroring of the
pair and swapping its images (exact, with K and the pose changed to match); photometric jitter.
Under DDP every rank gets the same number of batches per epoch (resampled shards, a fixed epoch
length), each (seed, epoch, rank, worker) draws its own reproducible stream, and a corrupt
sample is skipped and counted (``batch["skipped"]``), never fatal.
"""

from __future__ import annotations

import glob
import io
import json
import logging
import math
import random
from dataclasses import dataclass
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import IterableDataset

from datagen.schema import DEPTH_FIELDS, IMAGE_FIELDS, META_FIELD, PairRecord
from oetr.boxes import box_size
from oetr.model.evidence import CELL, EVIDENCE_CHANNELS, MatchEvidence, pair_evidence
from oetr.visibility import depth_overlap

logger = logging.getLogger("training")


@dataclass
class Augmentation:
    """Training augmentations (all probabilities per image).

    Attributes:
        crop_prob: chance of a random crop; the crop keeps the aspect ratio, its side is a
            uniform fraction in ``[min_crop, 1]`` of the image's, and it contains the box centre.
        min_crop: smallest crop side fraction.
        min_overlap: a crop leaving less overlap than this (either image) is undone.
        photometric_prob: chance of brightness/contrast/saturation/hue jitter, noise and blur.
        flip_prob: chance of mirroring both images left-right (per pair: a mirrored world is
            still a consistent scene, with ``K`` and ``T_0to1`` changed to match).
        swap_prob: chance of swapping the two images of the pair (both queries see both roles).
        brightness, contrast, saturation: maximum relative change; hue: maximum shift in degrees.
    """

    crop_prob: float = 0.5
    min_crop: float = 0.5
    min_overlap: float = 0.05
    photometric_prob: float = 0.8
    flip_prob: float = 0.0
    swap_prob: float = 0.5
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.25
    hue: float = 8.0


class BadSampleError(ValueError):
    """A shard sample that cannot be used; ``reason`` is a short key for the skip counts."""

    def __init__(self, key: str, reason: str):
        super().__init__(f"sample {key}: {reason}")
        self.reason = reason


def decode_sample(sample: dict) -> dict:
    """Raw tar entries -> ``record`` (PairRecord), RGB ``images`` and float32 ``depths`` (or None)."""
    key = sample.get("__key__", "?")
    try:
        record = PairRecord.from_json(sample[META_FIELD])
    except (KeyError, ValueError, TypeError) as e:
        raise BadSampleError(key, f"bad meta.json ({e})") from e
    images = []
    for k, field in enumerate(IMAGE_FIELDS):
        data = sample.get(field)
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        size = record.size0 if k == 0 else record.size1
        if bgr is None or [bgr.shape[1], bgr.shape[0]] != list(size):
            raise BadSampleError(key, f"{field} is missing, undecodable or not {size[0]}x{size[1]}")
        images.append(np.ascontiguousarray(bgr[..., ::-1]))
    depths = None
    if record.gt == "dense" and all(f in sample for f in DEPTH_FIELDS):
        depths = []
        units, sizes = (record.depth_unit0, record.depth_unit1), (record.depth_size0, record.depth_size1)
        for f, unit, size in zip(DEPTH_FIELDS, units, sizes, strict=True):
            try:
                depth = np.load(io.BytesIO(sample[f]), allow_pickle=False)
            except (ValueError, EOFError, OSError) as e:
                raise BadSampleError(key, f"{f} is not a readable .npy ({e})") from e
            if depth.ndim != 2 or size is None or [depth.shape[1], depth.shape[0]] != list(size):
                raise BadSampleError(key, f"{f} has shape {depth.shape}, not the record's depth size {size}")
            depths.append(depth.astype(np.float32) * unit)
    return {"record": record, "images": images, "depths": depths}


def crop_labels(record: PairRecord, depths, crops) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Ground truth of the pair after cropping image k to ``crops[k]`` (xyxy, stored-image pixels).

    Recomputed from the stored depth with datagen's definition (same tolerance); both boxes
    change, since image j may now see less of image i. Accurate to about half a stored-depth pixel.
    Returns the boxes (in the stored images' pixels, inside the crops) and the two overlaps.
    """
    scale = []
    for k in (0, 1):
        (w, h), (wd, hd) = (record.size0, record.depth_size0) if k == 0 else (record.size1, record.depth_size1)
        scale.append(np.array([wd / w, hd / h]))
    Ks = [np.diag([*scale[k], 1.0]) @ np.array(K) for k, K in enumerate((record.K0, record.K1))]
    regions = [np.asarray(crops[k], float) * np.tile(scale[k], 2) for k in (0, 1)]
    overlap0, overlap1, box0, box1 = depth_overlap(
        depths[0], Ks[0], depths[1], Ks[1], np.array(record.T_0to1), record.depth_tolerance or 0.02, 1, *regions
    )
    if box0 is None or box1 is None:
        return None, None, overlap0, overlap1
    return box0 / np.tile(scale[0], 2), box1 / np.tile(scale[1], 2), overlap0, overlap1


def _random_crop(size, box, rng: random.Random, min_crop: float) -> list[int]:
    """An aspect-preserving crop of an image of ``size`` that contains the box centre."""
    w, h = size
    f = rng.uniform(min_crop, 1.0)
    cw, ch = max(8, round(w * f)), max(8, round(h * f))
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    x0 = rng.uniform(max(0, cx - cw), min(w - cw, cx)) if cw < w else 0
    y0 = rng.uniform(max(0, cy - ch), min(h - ch, cy)) if ch < h else 0
    x0, y0 = round(min(max(x0, 0), w - cw)), round(min(max(y0, 0), h - ch))
    return [x0, y0, x0 + cw, y0 + ch]


def _photometric(rgb: np.ndarray, aug: Augmentation, rng: random.Random) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter, Gaussian noise and sometimes blur."""
    image = rgb.astype(np.float32)
    image = image * (1 + rng.uniform(-aug.brightness, aug.brightness))
    mean = image.mean()
    image = (image - mean) * (1 + rng.uniform(-aug.contrast, aug.contrast)) + mean
    hsv = cv2.cvtColor(np.clip(image, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-aug.hue, aug.hue) / 2) % 180  # OpenCV hue is degrees / 2
    hsv[..., 1] *= 1 + rng.uniform(-aug.saturation, aug.saturation)
    image = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    image += np.random.default_rng(rng.getrandbits(32)).normal(0, rng.uniform(0, 4), image.shape)
    if rng.random() < 0.2:
        image = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.3, 1.2))
    return np.clip(image, 0, 255).astype(np.uint8)


class PairProcessor:
    """Decoded sample -> fixed-size tensors (see the module docstring).

    Per image ``k``: ``image{k}`` ``(3, S, S)`` uint8 RGB (image top-left, zero padding),
    ``mask{k}`` ``(S, S)`` bool (True on the image), ``box{k}`` ``(4,)`` xyxy and ``size{k}`` ``(W, H)``
    in those pixels, ``K{k}`` ``(3, 3)`` for them, ``crop{k}`` (the xyxy region of the stored image
    it shows), ``overlap{k}``; per pair: ``T_0to1`` ``(4, 4)``, ``flipped`` (both images mirrored:
    stored pixel ``x`` of the crop shows at ``w - x``), ``key``, ``scale_ratio`` (of the stored
    pair), ``valid``; with ``evidence``, ``evidence{k}`` ``(C, S/8, S/8)``: the correspondence
    evidence of the final images (:mod:`oetr.model.evidence`), computed here in the loader's workers
    so that the training step need not.

    Args:
        resize: long side of each image after resizing (aspect ratio kept).
        pad_to: side of the square both images are padded to (>= resize, a multiple of 32).
        augmentation: training augmentations, or ``None`` (validation).
        evidence: compute the correspondence evidence (for a network with ``conf.evidence``).
    """

    def __init__(self, resize: int, pad_to: int, augmentation: Augmentation | None = None, evidence: bool = False):
        if pad_to < resize or pad_to % 32:
            raise ValueError(f"pad_to must be a multiple of 32 and >= resize, got pad_to={pad_to}, resize={resize}")
        self.resize, self.pad_to, self.augmentation = resize, pad_to, augmentation
        self.evidence = MatchEvidence() if evidence else None

    def placeholder(self) -> dict:
        """A blank sample with every field of a processed one, marked ``valid = False``."""
        sample = _placeholder_fields(self.pad_to)
        if self.evidence is not None:
            for k in (0, 1):
                sample[f"evidence{k}"] = torch.zeros(EVIDENCE_CHANNELS, self.pad_to // CELL, self.pad_to // CELL)
        return sample

    def __call__(self, decoded: dict, rng: random.Random) -> dict:
        record, images = decoded["record"], decoded["images"]
        boxes = [np.array(record.box0, float), np.array(record.box1, float)]
        overlaps = [record.overlap0, record.overlap1]
        crops = [[0, 0, *record.size0], [0, 0, *record.size1]]
        aug = self.augmentation
        if aug is not None and decoded["depths"] is not None:
            wanted = [rng.random() < aug.crop_prob for _ in (0, 1)]
            if any(wanted):
                trial = [
                    _random_crop(record.size0 if k == 0 else record.size1, boxes[k], rng, aug.min_crop)
                    if wanted[k]
                    else crops[k]
                    for k in (0, 1)
                ]
                box0, box1, o0, o1 = crop_labels(record, decoded["depths"], trial)
                if (
                    box0 is not None
                    and min(o0, o1) >= aug.min_overlap
                    and (box_size(np.stack([box0, box1])) >= 4).all()
                ):
                    boxes, overlaps, crops = [box0, box1], [o0, o1], trial
        out = {
            "key": record.key,
            "scale_ratio": record.scale_ratio,
            "T_0to1": torch.tensor(record.T_0to1, dtype=torch.float64),
        }
        for k in (0, 1):
            x0, y0, x1, y1 = crops[k]
            image = images[k][y0:y1, x0:x1]
            s = self.resize / max(image.shape[:2])
            w, h = max(1, round(image.shape[1] * s)), max(1, round(image.shape[0] * s))
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
            if aug is not None and rng.random() < aug.photometric_prob:
                image = _photometric(image, aug, rng)  # after resizing: cheaper, same statistics
            padded = np.zeros((3, self.pad_to, self.pad_to), np.uint8)
            padded[:, :h, :w] = image.transpose(2, 0, 1)
            mask = np.zeros((self.pad_to, self.pad_to), bool)
            mask[:h, :w] = True
            sx, sy = w / (x1 - x0), h / (y1 - y0)
            box = (boxes[k] - [x0, y0, x0, y0]) * [sx, sy, sx, sy]
            out[f"image{k}"] = torch.from_numpy(padded)  # (3, S, S) uint8 RGB
            out[f"mask{k}"] = torch.from_numpy(mask)
            out[f"box{k}"] = torch.tensor(box, dtype=torch.float32)
            out[f"size{k}"] = torch.tensor([w, h], dtype=torch.float32)
            out[f"overlap{k}"] = float(overlaps[k])
            K = np.array(record.K0 if k == 0 else record.K1)
            K[:2, 2] -= [x0, y0]  # crop, then resize (exact with corner-origin pixels)
            out[f"K{k}"] = torch.tensor(np.diag([sx, sy, 1.0]) @ K, dtype=torch.float64)
            out[f"crop{k}"] = torch.tensor(crops[k], dtype=torch.float32)  # in the stored image's pixels
        out["valid"] = True
        out["flipped"] = aug is not None and rng.random() < aug.flip_prob
        if out["flipped"]:
            _mirror(out)
        if aug is not None and rng.random() < aug.swap_prob:
            out = {_swapped(name): value for name, value in out.items()}
            out["T_0to1"] = torch.linalg.inv(out["T_0to1"])
        if self.evidence is not None:
            cells = (self.pad_to // CELL,) * 2
            out["evidence0"], out["evidence1"] = pair_evidence(self.evidence, *_valid_rgb(out), cells, cells)
        return out


def _valid_rgb(out: dict) -> tuple[np.ndarray, np.ndarray]:
    """The two processed images without their padding, ``(h, w, 3)`` uint8 RGB."""
    images = []
    for k in (0, 1):
        w, h = (int(v) for v in out[f"size{k}"])
        images.append(np.ascontiguousarray(out[f"image{k}"][:, :h, :w].permute(1, 2, 0).numpy()))
    return images[0], images[1]


def _placeholder_fields(pad_to: int) -> dict:
    """A blank processed sample (black square image, identity geometry): validation padding only."""
    sample = {"key": "", "scale_ratio": 1.0, "T_0to1": torch.eye(4, dtype=torch.float64)}
    for k in (0, 1):
        sample[f"image{k}"] = torch.zeros((3, pad_to, pad_to), dtype=torch.uint8)
        sample[f"mask{k}"] = torch.ones((pad_to, pad_to), dtype=torch.bool)
        sample[f"box{k}"] = torch.tensor([0.0, 0.0, pad_to, pad_to])
        sample[f"size{k}"] = torch.tensor([pad_to, pad_to], dtype=torch.float32)
        sample[f"overlap{k}"] = 0.0
        f, c = float(pad_to), pad_to / 2
        sample[f"K{k}"] = torch.tensor([[f, 0, c], [0, f, c], [0, 0, 1]], dtype=torch.float64)
        sample[f"crop{k}"] = torch.tensor([0.0, 0.0, pad_to, pad_to])
    return {**sample, "valid": False, "flipped": False}


def _mirror(out: dict) -> None:
    """Mirror both processed images left-right in place: pixel ``x`` -> ``w - x`` (corner origin).

    The camera frames are mirrored too (``X -> -X``, ``S = diag(-1, 1, 1)``), so that
    ``K' = [[fx, -s, w - cx], [0, fy, cy], [0, 0, 1]]`` keeps a positive focal length and
    ``T' = S T S`` stays a rotation and a translation.
    """
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    out["T_0to1"] = S @ out["T_0to1"] @ S
    for k in (0, 1):
        w = int(out[f"size{k}"][0])
        out[f"image{k}"][:, :, :w] = out[f"image{k}"][:, :, :w].flip(-1)
        x0, y0, x1, y1 = out[f"box{k}"].tolist()
        out[f"box{k}"] = torch.tensor([w - x1, y0, w - x0, y1], dtype=torch.float32)
        K = out[f"K{k}"].clone()
        K[0, 1], K[0, 2] = -K[0, 1], w - K[0, 2]
        out[f"K{k}"] = K


def _swapped(name: str) -> str:
    """``image0`` <-> ``image1`` (and every other per-image field); pair fields (``T_0to1``, which the
    caller inverts) unchanged."""
    if name == "T_0to1":
        return name
    return name[:-1] + {"0": "1", "1": "0"}[name[-1]] if name[-1] in "01" else name


def collate(samples: list[dict], skipped: int = 0) -> dict:
    """Stack a list of processed samples; strings and floats become lists/tensors."""
    batch = {}
    for name in samples[0]:
        values = [s[name] for s in samples]
        if isinstance(values[0], torch.Tensor):
            batch[name] = torch.stack(values)
        elif isinstance(values[0], bool | float | int):
            batch[name] = torch.tensor(values)
        else:
            batch[name] = values
    batch["skipped"] = torch.tensor(skipped)
    return batch


def expand_shards(spec: str | list[str], split: str) -> list[str]:
    """Shard URLs from a build folder (its manifest's ``split`` shards), a glob, a brace pattern
    (``shards-{000..009}.tar``), a ``pipe:`` command, or a list of those."""
    specs = [spec] if isinstance(spec, str) else list(spec)
    urls: list[str] = []
    for s in specs:
        path = Path(s)
        if path.is_dir() and (path / "manifest.json").is_file():
            manifest = json.loads((path / "manifest.json").read_text())
            urls += [str(path / shard) for shard in manifest["splits"].get(split, {}).get("shards", [])]
        elif "{" in s or s.startswith(("pipe:", "http:", "https:", "gs:", "s3:")):
            urls += wds.shardlists.expand_urls(s)
        else:
            matches = sorted(glob.glob(s))
            urls += matches if matches else [s]
    if not urls:
        raise FileNotFoundError(f"no {split} shards found in {spec!r}")
    return urls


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

    def _raw_samples(self, rng: random.Random):
        worker, workers = self._worker()
        if self.train:

            def shards():
                while True:
                    yield {"url": rng.choice(self.urls)}

            source = wds.tarfile_to_samples(handler=self._warn)(shards())
            buffer: list = []
            for sample in source:
                buffer.append(sample)
                if len(buffer) >= self.shuffle_buffer:
                    yield buffer.pop(rng.randrange(len(buffer)))
        else:
            source = wds.tarfile_to_samples(handler=self._warn)({"url": u} for u in self.urls)
            for index, sample in enumerate(source):
                if index % (self.world_size * workers) == self.rank * workers + worker:
                    yield sample

    @staticmethod
    def _warn(exn: Exception) -> bool:
        logger.warning("skipped unreadable shard data: %s", exn)
        return True

    def __iter__(self):
        # No cv2.setNumThreads here: in a forked worker of a process whose OpenCV pool has run, it hangs.
        worker, _ = self._worker()
        rng = random.Random(f"{self.seed}-{self.epoch}-{self.rank}-{worker}")
        batch, skipped, produced, first = [], 0, 0, None
        for raw in self._raw_samples(rng):
            try:
                processed = self.processor(decode_sample(raw), rng)
            except BadSampleError as e:
                skipped += 1
                logger.warning("skipped %s", e)
                continue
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

    def _manifest_pairs(self, split: str) -> int | None:
        for spec in [self.shards] if isinstance(self.shards, str) else self.shards:
            manifest = Path(spec) / "manifest.json"
            if manifest.is_file():
                return json.loads(manifest.read_text())["splits"].get(split, {}).get("pairs")
        return None

    def train_batches_per_rank(self) -> int:
        samples = self.epoch_samples or self._manifest_pairs("train")
        if not samples:
            raise ValueError("set epoch_samples: the training shards have no manifest to count them")
        _, world = self._rank()
        return max(1, math.ceil(samples / (self.batch_size * world)))

    def train_dataloader(self):
        urls = expand_shards(self.shards, "train")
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
        spec = self.val_shards if self.val_shards is not None else self.shards
        urls = expand_shards(spec, "val")
        rank, world = self._rank()
        total = self._manifest_pairs("val") if self.val_shards is None else None
        if total is None:
            total = sum(1 for _ in wds.tarfile_to_samples()({"url": u} for u in urls))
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
