"""The overlap modes of guided matching (``--overlap`` of ``oetr evaluate`` and ``oetr match``), checked in
one place, and the boxes each one guides with.

* ``none``: plain matching of the whole images;
* ``gt``: matching guided by the ground-truth boxes (the upper bound of guidance);
* ``model``: matching guided by the boxes an OETR checkpoint predicts;
* ``matches``: matching guided by the boxes of a cheap first matching pass (the baseline users try
  first, :mod:`oetr.guidance.first_pass`).

What the modes read of a pair and of a stream of pairs is stated here (:class:`GuidedPair`,
:class:`PairSource`) rather than imported: the evaluation's :class:`oetr.eval.pair_stream.Pair` and
:class:`~oetr.eval.pair_stream.PairInput` are such objects, and guidance does not import the evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from oetr.guidance.first_pass import MatchesOverlap

NONE, GT, MODEL, MATCHES = "none", "gt", "model", "matches"
OVERLAP_MODES = (NONE, GT, MODEL, MATCHES)
MODEL_INPUT = "model-input"  # skip reason: the network cannot take one of the images


class GuidedPair(Protocol):
    """A pair as the modes read it: ``(H, W, 3)`` uint8 RGB images and, for ``gt``, ``(4,)`` xyxy boxes."""

    key: str
    image0: np.ndarray
    image1: np.ndarray
    box0: np.ndarray | None
    box1: np.ndarray | None


class PairSource(Protocol):
    """A stream of pairs as :func:`check_modes` reads it: whether its pairs carry boxes, and its name."""

    has_boxes: bool
    description: str


class ModelInputError(ValueError):
    """The model cannot take a pair's images (e.g. one is smaller than the network stride)."""


def check_modes(modes: Sequence[str], pair_input: PairSource | None = None, model=None) -> list[str]:
    """``modes`` as a list, or a ``ValueError`` naming the problem: no mode, an unknown or repeated one;
    with ``pair_input``, also what the modes need: ground-truth boxes in its pairs for ``gt``, a
    ``model`` for ``model``."""
    modes = list(modes)
    unknown = [m for m in modes if m not in OVERLAP_MODES]
    if unknown or not modes or len(set(modes)) != len(modes):
        raise ValueError(f"overlap modes must be distinct ones of {', '.join(OVERLAP_MODES)}, got {modes}")
    if pair_input is None:
        return modes
    if GT in modes and not pair_input.has_boxes:
        raise ValueError(
            f"--overlap gt needs ground-truth boxes, which the pairs of {pair_input.description} do not have "
            "(shards and OETR-assets pairs files have them, SuperGlue pairs files do not)"
        )
    if MODEL in modes and model is None:
        raise ValueError("--overlap model needs a model (a checkpoint)")
    return modes


@dataclass(frozen=True)
class OverlapSources:
    """What the estimated modes need: the ``model`` and the ``matches`` mode's first pass, plus the
    cache identities of both (``model_digest``: :func:`oetr.eval.cache.model_digest`)."""

    model: object = None
    first_pass: MatchesOverlap | None = None
    model_digest: str | None = None

    def identity(self, mode: str, pair: GuidedPair):
        """The overlap source of ``mode`` in a cache identity (see :mod:`oetr.eval.cache`)."""
        if mode == GT:
            return [None if box is None else [float(v) for v in box] for box in (pair.box0, pair.box1)]
        if mode == MODEL:
            return self.model_digest
        if mode == MATCHES:
            return self.first_pass.settings()
        return None


def overlap_boxes(
    mode: str, pair: GuidedPair, sources: OverlapSources, model_threads: int | None = None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The ``(4,)`` xyxy boxes (image pixels) that guide matching in ``mode``: none, the ground truth,
    or those of :func:`image_boxes`.

    Raises:
        ValueError: ``gt`` for a pair without boxes, and what :func:`image_boxes` raises;
        ModelInputError: an image the model cannot take (the message names the pair).
    """
    if mode == GT:
        if pair.box0 is None or pair.box1 is None:
            raise ValueError(f"pair {pair.key}: no ground-truth boxes for --overlap gt")
        return pair.box0, pair.box1
    try:
        return image_boxes(mode, pair.image0, pair.image1, sources, model_threads)
    except ModelInputError as e:
        raise ModelInputError(f"pair {pair.key}: {e}") from e


def image_boxes(
    mode: str, image0: np.ndarray, image1: np.ndarray, sources: OverlapSources, model_threads: int | None = None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The ``(4,)`` xyxy boxes (image pixels) of two ``(H, W, 3)`` uint8 RGB images in a mode that needs
    no ground truth: none, the model's prediction (with ``model_threads`` torch threads), or the first
    matching pass's.

    Raises:
        ValueError: ``model`` without a model, ``matches`` without a first pass, ``gt`` or an unknown mode;
        ModelInputError: an image the model cannot take.
    """
    if mode == NONE:
        return None, None
    if mode == MODEL:
        if sources.model is None:
            raise ValueError("--overlap model needs a model (a checkpoint)")
        try:
            boxes = sources.model.predict(image0, image1, color="rgb", threads=model_threads)
        except (TypeError, ValueError) as e:
            raise ModelInputError(str(e)) from e
        return boxes["box0"], boxes["box1"]
    if mode == MATCHES:
        if sources.first_pass is None:
            raise ValueError("--overlap matches needs a first-pass estimator (MatchesOverlap)")
        return sources.first_pass(image0, image1)
    if mode == GT:
        raise ValueError("--overlap gt needs ground-truth boxes, which images alone do not have")
    raise ValueError(f"unknown overlap mode {mode!r}; choose from {', '.join(OVERLAP_MODES)}")
