"""One decoded shard sample -> the fixed-size tensors of a training or validation example.

Both images are resized with the aspect ratio kept (long side ``resize``) and padded to a square of
side ``pad_to`` (with padding masks), their ground-truth boxes and cameras carried along. In
training, augmentations (:mod:`training.augment`) come first: random crops, and zoom crops (one image cut to a
window up to 8 times smaller inside its overlap, so that it lies inside the other: large scale changes from real
pixels), which change the overlap and its scale ratio, with the boxes of *both* images recomputed exactly from the
depth stored in the shard; photometric jitter; mirroring of the pair and swapping its two views (exact,
with the cameras and the pose changed to match, :mod:`oetr.geometry.cameras`).
"""

from __future__ import annotations

import random
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from oetr.data.records import PairRecord
from oetr.data.shard_samples import ShardSample
from oetr.geometry.boxes import box_size
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.geometry.visibility import depth_overlap
from oetr.model.evidence import CELL, EVIDENCE_CHANNELS, MatchEvidence, pair_evidence
from training.augment import Augmentation, photometric, random_crop, zoom_crop


def crop_labels(record: PairRecord, depths, crops) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Ground truth of the pair after cropping image k to ``crops[k]`` (xyxy, stored-image pixels).

    Recomputed from the stored depth with datagen's definition (same tolerance); both boxes
    change, since image j may now see less of image i. Accurate to about half a stored-depth pixel.
    Returns the boxes (in the stored images' pixels, inside the crops) and the two overlaps.
    """
    geometry = record.geometry
    cameras = [geometry.camera0.resized(*record.depth_size0), geometry.camera1.resized(*record.depth_size1)]
    scale = [
        np.array([c.width / s.width, c.height / s.height])
        for c, s in zip(cameras, (geometry.camera0, geometry.camera1), strict=True)
    ]
    regions = [np.asarray(crops[k], float) * np.tile(scale[k], 2) for k in (0, 1)]
    at_depth = PairGeometry(*cameras, geometry.T_0to1)  # the cameras of the stored depth maps
    overlap0, overlap1, box0, box1 = depth_overlap(
        depths[0], depths[1], at_depth, record.depth_tolerance or 0.02, 1, *regions
    )
    if box0 is None or box1 is None:
        return None, None, overlap0, overlap1
    return box0 / np.tile(scale[0], 2), box1 / np.tile(scale[1], 2), overlap0, overlap1


@dataclass
class ProcessedView:
    """One image of a processed pair, before padding.

    Attributes:
        image: ``(h, w, 3)`` uint8 RGB, the crop resized; camera: its camera (``w x h``).
        box: ``(4,)`` xyxy ground-truth overlap box in its pixels; overlap: its overlap.
        crop: ``(4,)`` xyxy region of the stored image it shows.
    """

    image: np.ndarray
    camera: Camera
    box: np.ndarray
    overlap: float
    crop: list[int]

    def mirrored(self) -> ProcessedView:
        """Mirrored left-right: pixel ``x -> w - x`` (corner origin), camera frame ``X -> -X``."""
        w = self.camera.width
        x0, y0, x1, y1 = self.box
        box = np.array([w - x1, y0, w - x0, y1])
        return ProcessedView(
            np.ascontiguousarray(self.image[:, ::-1]), self.camera.mirrored(), box, self.overlap, self.crop
        )

    def tensors(self, pad_to: int) -> dict:
        """``image`` ``(3, S, S)`` uint8 (image top-left, zero padding), ``mask`` ``(S, S)`` bool (True on
        the image), ``box`` ``(4,)``, ``size`` ``(w, h)``, ``K`` ``(3, 3)``, ``crop``, ``overlap``."""
        h, w = self.image.shape[:2]
        padded = np.zeros((3, pad_to, pad_to), np.uint8)
        padded[:, :h, :w] = self.image.transpose(2, 0, 1)
        mask = np.zeros((pad_to, pad_to), bool)
        mask[:h, :w] = True
        return {
            "image": torch.from_numpy(padded),
            "mask": torch.from_numpy(mask),
            "box": torch.tensor(self.box, dtype=torch.float32),
            "size": torch.tensor([w, h], dtype=torch.float32),
            "overlap": float(self.overlap),
            "K": torch.tensor(self.camera.K, dtype=torch.float64),
            "crop": torch.tensor(self.crop, dtype=torch.float32),  # in the stored image's pixels
        }


def flatten(pair: dict, views: list[dict]) -> dict:
    """The batch layout: pair fields as they are, view ``k``'s field ``name`` as ``name{k}``."""
    return {**pair, **{f"{name}{k}": value for k, view in enumerate(views) for name, value in view.items()}}


class PairProcessor:
    """Decoded sample -> fixed-size tensors (see the module docstring).

    Per image ``k`` (:meth:`ProcessedView.tensors`): ``image{k}``, ``mask{k}``, ``box{k}``, ``size{k}``,
    ``K{k}``, ``crop{k}``, ``overlap{k}``; per pair: ``T_0to1`` ``(4, 4)``, ``flipped`` (both images
    mirrored: stored pixel ``x`` of the crop shows at ``w - x``), ``key``, ``scale_ratio`` (of the stored
    pair), ``valid``; with ``evidence``, ``evidence{k}`` ``(C, S/8, S/8)``: the correspondence evidence of
    the final images (:mod:`oetr.model.evidence`), computed here in the loader's workers so that the
    training step need not.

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
        """A blank sample with every field of a processed one (black square images, identity geometry),
        marked ``valid = False``: validation padding only."""
        f, c = float(self.pad_to), self.pad_to / 2
        camera = Camera(np.array([[f, 0, c], [0, f, c], [0, 0, 1]]), self.pad_to, self.pad_to)
        square = [0, 0, self.pad_to, self.pad_to]
        blank = ProcessedView(
            np.zeros((self.pad_to, self.pad_to, 3), np.uint8), camera, np.array(square, float), 0.0, square
        )
        pair = {
            "key": "",
            "scale_ratio": 1.0,
            "T_0to1": torch.eye(4, dtype=torch.float64),
            "valid": False,
            "flipped": False,
        }
        sample = flatten(pair, [blank.tensors(self.pad_to), blank.tensors(self.pad_to)])
        if self.evidence is not None:
            for k in (0, 1):
                sample[f"evidence{k}"] = torch.zeros(EVIDENCE_CHANNELS, self.pad_to // CELL, self.pad_to // CELL)
        return sample

    def _crops(self, decoded: ShardSample, rng: random.Random) -> tuple[list, list, list]:
        """Boxes, overlaps and crops of both images: the stored ones, or those of a random crop."""
        record = decoded.record
        boxes = [np.array(record.box0, float), np.array(record.box1, float)]
        overlaps = [record.overlap0, record.overlap1]
        crops = [[0, 0, *record.size0], [0, 0, *record.size1]]
        aug = self.augmentation
        if aug is None or decoded.depths is None:
            return boxes, overlaps, crops
        sizes = (record.size0, record.size1)
        if aug.zoom_prob and rng.random() < aug.zoom_prob:
            k = rng.randrange(2)
            trial = list(crops)
            trial[k] = zoom_crop(sizes[k], boxes[k], rng, aug.zoom_range)
            box0, box1, o0, o1 = crop_labels(record, decoded.depths, trial)
            zoomed = (o0, o1)[k]
            if box0 is not None and zoomed >= aug.zoom_min_overlap and (box_size(np.stack([box0, box1])) >= 4).all():
                return [box0, box1], [o0, o1], trial
        wanted = [rng.random() < aug.crop_prob for _ in (0, 1)]
        if not any(wanted):
            return boxes, overlaps, crops
        trial = [random_crop(sizes[k], boxes[k], rng, aug.min_crop) if wanted[k] else crops[k] for k in (0, 1)]
        box0, box1, o0, o1 = crop_labels(record, decoded.depths, trial)
        if box0 is None or min(o0, o1) < aug.min_overlap or (box_size(np.stack([box0, box1])) < 4).any():
            return boxes, overlaps, crops
        return [box0, box1], [o0, o1], trial

    def _view(self, image: np.ndarray, camera: Camera, crop, box, overlap, rng: random.Random) -> ProcessedView:
        x0, y0, x1, y1 = crop
        image = image[y0:y1, x0:x1]
        s = self.resize / max(image.shape[:2])
        w, h = max(1, round(image.shape[1] * s)), max(1, round(image.shape[0] * s))
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        aug = self.augmentation
        if aug is not None and rng.random() < aug.photometric_prob:
            image = photometric(image, aug, rng)  # after resizing: cheaper, same statistics
        sx, sy = w / (x1 - x0), h / (y1 - y0)
        box = (box - [x0, y0, x0, y0]) * [sx, sy, sx, sy]
        return ProcessedView(image, camera.cropped(x0, y0, x1, y1).resized(w, h), box, overlap, list(crop))

    def __call__(self, decoded: ShardSample, rng: random.Random) -> dict:
        record, aug = decoded.record, self.augmentation
        geometry = record.geometry
        boxes, overlaps, crops = self._crops(decoded, rng)
        cameras = (geometry.camera0, geometry.camera1)
        views = [self._view(decoded.images[k], cameras[k], crops[k], boxes[k], overlaps[k], rng) for k in (0, 1)]
        T_0to1: Pose = geometry.T_0to1
        flipped = aug is not None and rng.random() < aug.flip_prob
        if flipped:  # a mirrored world is still a consistent scene
            views, T_0to1 = [v.mirrored() for v in views], T_0to1.mirrored()
        if aug is not None and rng.random() < aug.swap_prob:  # both queries see both roles
            views, T_0to1 = views[::-1], T_0to1.inv()
        pair = {"key": record.key, "scale_ratio": record.scale_ratio, "T_0to1": torch.tensor(T_0to1.matrix)}
        out = flatten({**pair, "valid": True, "flipped": flipped}, [v.tensors(self.pad_to) for v in views])
        if self.evidence is not None:
            cells = (self.pad_to // CELL,) * 2
            out["evidence0"], out["evidence1"] = pair_evidence(
                self.evidence, views[0].image, views[1].image, cells, cells
            )
        return out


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
