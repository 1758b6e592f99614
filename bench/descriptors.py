"""The global image descriptors considered for ``oetr pairs --retrieval`` (``bench/pairs.py --descriptors``
compares them; :mod:`oetr.pair_selection.retrieval` holds the chosen one). Each maps image paths and a long side (px) to
``(n, D)`` unit-norm descriptors compared by dot product; the SIFT words are fitted to the images themselves.

    python bench/descriptors.py --fit-vocabulary ../shared/data/photos_bsds500 oetr/weights/xfeat-vlad32.npy

writes the shipped VLAD vocabulary (:mod:`oetr.pair_selection.retrieval`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual name)

from oetr.model.efficientnet import EfficientNetLite0, load_efficientnet_weights
from oetr.model.inference import resize_long_side
from oetr.pair_selection.retrieval import VOCABULARY, fit_vocabulary, global_descriptors, image_cells, shipped_trunk

PHOTO_CELLS = 200  # cells drawn from each photograph for the vocabulary
PHOTO_LONG_SIDE = 480  # px


def _read(path: str) -> np.ndarray:
    return cv2.imread(path, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)


def xfeat_mean(paths: list[str], long_side: int) -> np.ndarray:
    """The mean of the shipped network's XFeat cells, L2-normalised (64-D)."""
    trunk = shipped_trunk()
    means = np.stack([image_cells(trunk, _read(p), long_side).astype(np.float32).mean(0) for p in paths])
    return means / np.linalg.norm(means, axis=1, keepdims=True)


def xfeat_vlad(paths: list[str], long_side: int) -> np.ndarray:
    """:func:`oetr.pair_selection.retrieval.global_descriptors` (the chosen one)."""
    return global_descriptors(_read, paths, long_side)


@torch.inference_mode()
def efficientnet_gem(paths: list[str], long_side: int, p: float = 3.0) -> np.ndarray:
    """ImageNet EfficientNet-Lite0's 1280-channel head activations, GeM-pooled (p = 3), L2-normalised."""
    net = EfficientNetLite0()
    load_efficientnet_weights(net)
    net.eval()
    out = []
    for path in paths:
        rgb, _ = resize_long_side(_read(path)[..., ::-1].copy(), long_side)
        x = torch.from_numpy(rgb.transpose(2, 0, 1).copy()).float()[None]
        (f,) = net.features(EfficientNetLite0.normalize(x), (7,))
        f = net.relu(net._bn1(net._conv_head(f)))[0]
        out.append(F.normalize(f.clamp(min=1e-6).pow(p).mean(dim=(1, 2)).pow(1 / p), dim=0).numpy())
    return np.stack(out)


def sift_words(paths: list[str], long_side: int, words: int = 256) -> np.ndarray:
    """RootSIFT (2000 per image) in a bag of ``words`` k-means words, tf-idf weighted, L2-normalised."""
    sift = cv2.SIFT_create(nfeatures=2000)
    descriptors = []
    for path in paths:
        grey, _ = resize_long_side(cv2.cvtColor(_read(path), cv2.COLOR_BGR2GRAY), long_side)
        _, d = sift.detectAndCompute(grey, None)
        descriptors.append(np.sqrt(d / (d.sum(1, keepdims=True) + 1e-7)).astype(np.float32))
    centres = fit_vocabulary(descriptors, words)
    bias = 0.5 * (centres * centres).sum(1)
    counts = np.stack([np.bincount(np.argmax(d @ centres.T - bias, 1), minlength=words) for d in descriptors])
    idf = np.log(len(paths) / np.maximum((counts > 0).sum(0), 1))
    h = counts / counts.sum(1, keepdims=True) * idf
    return h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)


CANDIDATES: dict[str, Callable[[list[str], int], np.ndarray]] = {
    "XFeat cells, mean": xfeat_mean,
    "XFeat cells, VLAD-32 (chosen)": xfeat_vlad,
    "EfficientNet-Lite0 ImageNet, GeM": efficientnet_gem,
    "RootSIFT, 256 words, tf-idf": sift_words,
}


def fit_photo_vocabulary(photos: Path) -> np.ndarray:
    """The ``(VOCABULARY, 64)`` float32 XFeat centres of every other ``.jpg`` under ``photos`` (sorted by path),
    :data:`PHOTO_CELLS` cells of each drawn with seed 0, at :data:`PHOTO_LONG_SIDE` px."""
    trunk, rng = shipped_trunk(), np.random.default_rng(0)
    cells = []
    for path in sorted(str(p) for p in photos.rglob("*.jpg"))[::2]:
        c = image_cells(trunk, _read(path), PHOTO_LONG_SIDE)
        cells.append(c[rng.choice(len(c), PHOTO_CELLS, replace=False)])
    return fit_vocabulary(cells, VOCABULARY).astype(np.float32)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="fit the shipped VLAD vocabulary of oetr.pair_selection.retrieval")
    parser.add_argument("--fit-vocabulary", nargs=2, type=Path, metavar=("PHOTOS", "OUT"), required=True)
    photos, out = parser.parse_args().fit_vocabulary
    torch.set_num_threads(1)
    np.save(out, fit_photo_vocabulary(photos))
