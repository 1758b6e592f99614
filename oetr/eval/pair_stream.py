"""What ``oetr evaluate`` consumes: a stream of image pairs with their ground truth, or counted skips; and
what it makes of each pair: its outcome in every overlap mode (:class:`PairOutcome`, :class:`ModeOutcome`)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from oetr.eval.cache import image_digest
from oetr.eval.metrics import PairResult, PoseErrors
from oetr.geometry.boxes import scale_ratio
from oetr.geometry.cameras import PairGeometry
from oetr.guidance.matching import PairMatches

UNREADABLE_IMAGE = "unreadable-image"
BAD_SAMPLE = "bad-sample"
UNREADABLE_SHARD = "unreadable-shard"


class InputError(ValueError):
    """An input that cannot be evaluated at all; the message names the file (and line)."""


@dataclass(frozen=True)
class EncodedImages:
    """A pair's two images before decoding.

    Attributes:
        sizes: ``((W0, H0), (W1, H1))`` as matched, read from the headers.
        digest: identifies the pixels as matched (:func:`oetr.eval.cache.encoded_digest`): the cache key.
        decode: ``() -> (image0, image1)`` as matched; raises :class:`UndecodableError` for bytes whose
            header passed but that do not decode after all.
    """

    sizes: tuple[tuple[int, int], tuple[int, int]]
    digest: str
    decode: Callable[[], tuple[np.ndarray, np.ndarray]]


class UndecodableError(ValueError):
    """A pair whose images passed the header checks but do not decode: :attr:`skipped` says how it is counted."""

    def __init__(self, skipped: Skipped):
        super().__init__(skipped.message)
        self.skipped = skipped


class Pair:
    """One evaluation pair; its images given decoded or, from an input, decoded when first read.

    Attributes:
        key: identifier, no dots or path separators (it names files).
        name0, name1: the images as the input names them.
        image0, image1: ``(H, W, 3)`` uint8 RGB, as matched (turned, for a SuperGlue rotation); reading
            either decodes both, once (:class:`UndecodableError` for a pair that does not decode).
        sizes: ``((W0, H0), (W1, H1))`` of the images as matched, known without decoding them.
        digest: identifies the images' pixels for the match cache (:mod:`oetr.eval.cache`).
        geometry: the cameras of these images and ``T_0to1``.
        box0, box1: ``(4,)`` ground-truth overlap boxes (xyxy, image pixels), or ``None``.
    """

    def __init__(
        self,
        key: str,
        name0: str,
        name1: str,
        image0: np.ndarray,
        image1: np.ndarray,
        geometry: PairGeometry,
        box0: np.ndarray | None = None,
        box1: np.ndarray | None = None,
    ):
        self.key, self.name0, self.name1, self.geometry, self.box0, self.box1 = key, name0, name1, geometry, box0, box1
        self._images, self._encoded = (image0, image1), None

    @classmethod
    def encoded(
        cls,
        key: str,
        name0: str,
        name1: str,
        images: EncodedImages,
        geometry: PairGeometry,
        box0: np.ndarray | None = None,
        box1: np.ndarray | None = None,
    ) -> Pair:
        """A pair whose ``images`` are decoded when first read."""
        pair = cls(key, name0, name1, None, None, geometry, box0, box1)
        pair._images, pair._encoded = None, images
        return pair

    @property
    def image0(self) -> np.ndarray:
        return self.images()[0]

    @property
    def image1(self) -> np.ndarray:
        return self.images()[1]

    def images(self) -> tuple[np.ndarray, np.ndarray]:
        """Both images, decoded on the first call (:class:`UndecodableError` for a pair that does not decode)."""
        if self._images is None:
            self._images = self._encoded.decode()
        return self._images

    @property
    def sizes(self) -> tuple[tuple[int, int], tuple[int, int]]:
        if self._encoded is not None:
            return self._encoded.sizes
        return tuple((image.shape[1], image.shape[0]) for image in self._images)

    @property
    def digest(self) -> str:
        return self._encoded.digest if self._encoded is not None else image_digest(*self._images)

    @property
    def scale_ratio(self) -> float | None:
        """Paper Eq. 5 on the ground-truth boxes (the scale-ratio strata), ``None`` without boxes."""
        if self.box0 is None or self.box1 is None:
            return None
        return float(scale_ratio(self.box0, self.box1))


@dataclass(frozen=True)
class Skipped:
    """A pair (or a shard) that could not be evaluated: ``reason`` is a short key, ``message`` says why."""

    key: str
    reason: str
    message: str


@dataclass
class PairInput:
    """An opened input.

    Attributes:
        description: what was read (for the report).
        pairs: the stream of pairs, read lazily and once.
        total: the number of pairs the input holds, when known before reading it.
        has_boxes: whether its pairs carry ground-truth boxes.
    """

    description: str
    pairs: Iterable[Pair | Skipped]
    total: int | None
    has_boxes: bool


@dataclass
class ModeOutcome:
    """One pair matched in one overlap mode.

    Attributes:
        box0, box1: the boxes that guided matching (xyxy, image pixels), ``None`` for ``none``.
        matched: keypoints and matches (original pixels), the matching path and windows.
        result: the pair's metrics (first estimator, main threshold).
        poses: every estimator's pose at every threshold: ``{estimator: {threshold px: PoseErrors}}``.
        seconds: wall time of boxes (model prediction) plus matching, when they were computed.
        cached: the matches came from the cache.
    """

    mode: str
    box0: np.ndarray | None
    box1: np.ndarray | None
    matched: PairMatches
    result: PairResult
    poses: dict[str, dict[float, PoseErrors]]
    seconds: float
    cached: bool = False


@dataclass
class PairOutcome:
    """A pair and its outcome in every mode (in the order the modes were asked for)."""

    pair: Pair
    modes: dict[str, ModeOutcome]
