"""Global image descriptors for choosing pairs: VLAD of the shipped lite network's XFeat cells.

Each image is shrunk to a long side of ``long_side`` px (640 by default; ``oetr pairs`` allows at most
:data:`oetr.data.images.MAX_LONG_SIDE`, 8192: XFeat's activations take 340 MB at 2048 x 1536 px, so about 5 GB at
8192 x 6144), never enlarged: an image smaller than that is described at its own size (enlarging adds no detail, and
memory grows with the square of the side: a square image enlarged to 100000 px is 30 GB of RGB bytes), and described
by the frozen XFeat backbone of the shipped ``lite`` OETR network (:meth:`oetr.model.OETR.pretrained`; the weights
ship in the package, nothing is downloaded): one L2-normalised 64-D descriptor per 8x8 px cell. Each image becomes
the VLAD of its cells over a fixed vocabulary of :data:`VOCABULARY` centres (residuals to their nearest centre
summed per centre, signed square root, each centre's block L2-normalised, then the whole): ``32 x 64 = 2048``
floats, compared by dot product. The vocabulary ships in ``oetr/weights/xfeat-vlad32.npy`` (``(32, 64)`` float32,
8 KB): k-means (:func:`fit_vocabulary`, seed 0) of 200 cells drawn from each of 250 BSDS500 photographs
(every other file of ``../shared/data/photos_bsds500`` by name, at 480 px; ``python bench/descriptors.py
--fit-vocabulary``). A vocabulary fitted to the collection itself is worse on small sets: its centres are the
means of the very cells they describe, so the residual sums of a few views of one place cancel (six views of
two places, made in the tests, paired across the places).

Why this one (``python bench/pairs.py --descriptors`` measures it): top-N recall, the share of each image's N
partners sharing the most 3D points in an exhaustive SIFT reconstruction (640 px) that the pairs of each image's N
nearest hold, at N = 3 / 5, and CPU milliseconds an image (its decoding included: most of it for Strecha's 3072 x
2048 JPEGs), all at 640 px, one torch thread:

===================================  ============  =============  ===========  ===========  ==============
descriptor                           fountain-P11  Herz-Jesus-P8  Sceaux       Monstree     CPU ms/image
===================================  ============  =============  ===========  ===========  ==============
XFeat cells, mean                    0.97 / 0.84   0.88 / 1.00    0.45 / 0.73  0.64 / 0.66  78-195
**XFeat cells, VLAD-32** (chosen)    0.94 / 1.00   0.96 / 0.95    0.88 / 0.95  0.84 / 0.78  80-159
EfficientNet-Lite0 (ImageNet), GeM   0.94 / 0.91   0.96 / 1.00    0.64 / 0.80  0.72 / 0.75  145-221
RootSIFT bag of 256 words, tf-idf    0.85 / 0.82   0.92 / 0.88    0.64 / 0.80  0.51 / 0.52  182-214
===================================  ============  =============  ===========  ===========  ==============

The recalls are those of the code since large images are shrunk by halvings first
(:func:`oetr.model.inference.resize_long_side`), against the same references; the CPU times were measured before
it. The earlier resize gave the chosen descriptor 0.92 / 0.95 on Herz-Jesus-P8 and the same elsewhere, and moved
the others by up to 0.12 (RootSIFT on fountain-P11).

VLAD of XFeat cells is the best on the two walks around an object (Sceaux, Monstree: by 0.03-0.24) and within
0.05 of the best on Strecha, at about the cost of the plain mean, with weights the package already holds (the
ImageNet network needs another wheel). XFeat was trained for matching, so its cells describe local structure that
two views of a place share; the ImageNet network describes what the image is a picture of (the same building from
every side). In a side run (before the halvings) against the same Strecha references and 1024 px reconstructions
of Sceaux and Monstree, the shipped vocabulary scored 0.94 / 1.00, 0.92 / 0.95, 0.82 / 0.91, 0.86 / 0.79 and one
fitted to each collection 0.94 / 0.95, 0.96 / 0.93, 0.82 / 0.80, 0.80 / 0.70.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from oetr.model.inference import normalize_image, resized_rgb
from oetr.model.trunks import FrozenTrunk

VOCABULARY = 32  # VLAD centres
LONG_SIDE = 640  # px, the images' long side for their descriptors
FIT_CELLS = 50_000  # at most this many cells (drawn with the seed) fit the vocabulary
KMEANS_STEPS = 20
VOCABULARY_FILE = Path(__file__).parents[1] / "weights" / "xfeat-vlad32.npy"


def shipped_trunk() -> FrozenTrunk:
    """The XFeat backbone of the shipped lite network, in eval mode (its weights come with the package)."""
    from oetr.model import OETR

    return OETR.pretrained().backbone


@torch.inference_mode()
def image_cells(trunk: FrozenTrunk, image: np.ndarray, long_side: int = LONG_SIDE, color: str = "bgr") -> np.ndarray:
    """``(h*w, 64)`` float16 L2-normalised XFeat descriptors of ``image`` (``uint8`` ``(H, W, 3)``) shrunk to a
    long side of ``long_side`` px (an image already smaller is kept at its size), one per 8x8 px cell."""
    rgb, _ = resized_rgb(image, min(long_side, max(image.shape[:2])), color)
    cells = trunk.image_features(normalize_image(rgb)[None])[0]  # [64, h, w]
    return cells.flatten(1).T.numpy().astype(np.float16)


def _nearest(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of each row of ``x`` ``(M, D)``'s nearest centre ``(k, D)`` (Euclidean)."""
    return np.argmax(x @ centres.T - 0.5 * (centres * centres).sum(1), axis=1)


def fit_vocabulary(cells: Sequence[np.ndarray], k: int = VOCABULARY, seed: int = 0) -> np.ndarray:
    """``(k, D)`` float32 k-means centres of the cells of all images (at most :data:`FIT_CELLS` of them,
    drawn with ``seed``; initial centres drawn likewise, :data:`KMEANS_STEPS` Lloyd steps)."""
    x = np.concatenate(cells).astype(np.float32)
    rng = np.random.default_rng(seed)
    if len(x) > FIT_CELLS:
        x = x[np.sort(rng.choice(len(x), FIT_CELLS, replace=False))]
    if len(x) < k:
        raise ValueError(f"{len(x)} cells cannot fit {k} centres: the images are too small")
    centres = x[np.sort(rng.choice(len(x), k, replace=False))].copy()
    for _ in range(KMEANS_STEPS):
        nearest = _nearest(x, centres)
        for j in range(k):
            members = x[nearest == j]
            if len(members):  # an empty centre keeps its place
                centres[j] = members.mean(0)
    return centres


def vlad(cells: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``(k * D,)`` float32 VLAD of one image's ``(M, D)`` cells: per-centre residual sums, signed square
    root, each centre's block L2-normalised, then the whole vector."""
    x = cells.astype(np.float32)
    nearest = _nearest(x, centres)
    sums = np.zeros_like(centres)
    np.add.at(sums, nearest, x - centres[nearest])
    sums = np.sign(sums) * np.sqrt(np.abs(sums))
    sums /= np.maximum(np.linalg.norm(sums, axis=1, keepdims=True), 1e-12)
    flat = sums.ravel()
    return flat / max(float(np.linalg.norm(flat)), 1e-12)


def shipped_vocabulary() -> np.ndarray:
    """The ``(VOCABULARY, 64)`` float32 centres of ``oetr/weights/xfeat-vlad32.npy`` (module docstring)."""
    centres = np.load(VOCABULARY_FILE, allow_pickle=False)
    if centres.shape != (VOCABULARY, 64) or centres.dtype != np.float32:
        raise ValueError(f"{VOCABULARY_FILE}: expected ({VOCABULARY}, 64) float32 centres, got {centres.shape}")
    return centres


def global_descriptors(
    read: Callable[[str], np.ndarray],
    names: Sequence[str],
    long_side: int = LONG_SIDE,
    trunk: FrozenTrunk | None = None,
    centres: np.ndarray | None = None,
) -> np.ndarray:
    """``(n, VOCABULARY * 64)`` unit-norm descriptors of the images ``names`` (``read(name)``: a ``uint8``
    ``(H, W, 3)`` BGR image), over ``centres`` (default: the shipped vocabulary)."""
    trunk = trunk or shipped_trunk()
    centres = shipped_vocabulary() if centres is None else centres
    return np.stack([vlad(image_cells(trunk, read(name), long_side), centres) for name in names])


def similarity(descriptors: np.ndarray) -> np.ndarray:
    """``(n, n)`` dot products of the ``(n, D)`` unit-norm descriptors (cosine similarity, in ``[-1, 1]``)."""
    d = descriptors.astype(np.float64)
    return d @ d.T
