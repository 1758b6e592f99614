"""The guided pass of a checked pair on what its plain pass found: an image whose crop keeps plain matching's
resolution is matched on plain's keypoints instead of being detected again.

:func:`oetr.guidance.check.checked_match` matches a pair plain first and its crops only where that is not enough.
The crop of the image whose overlap is the larger one keeps plain's resize ratio
(:func:`oetr.guidance.matching.plan_windows`: only the other one is enlarged), so detecting it again finds, inside
the crop, what plain detection found there. So:

* a window at plain's resolution (:func:`keeps_plain_resolution`: its size resized by plain's ratios is its output
  size, to the pixel) is matched on **plain's keypoints inside it** (:meth:`~oetr.guidance.matching.Window.holds`),
  in window pixels at plain's resolution, with the window's size at that resolution as the image size (as its crop
  would have been matched); their image coordinates are plain's, to the bit;
* any other window (enlarged, even slightly, or shrunk by the crops' long-side cap) is cropped, resized and
  detected on its own, as before.

What changes against detecting that crop: its keypoints are those plain matching's budget kept in the whole
image (a crop detected with the whole budget keeps weaker ones too), and none are lost or added along the crop's
border. On hard pairs this saves one of the guided pass's two detections (``bench/guided.py``); on the real dev
sets the default gate's results are those of detecting both crops (``docs/benchmarks.md``, "Checked guidance's
cost on hard pairs"), where serving slightly enlarged crops from plain's keypoints too changed them.

Plain results read from a cache have no descriptors: the image is then detected again on its plain window,
which gives the same keypoints (detection is deterministic), so a result does not depend on where plain's came
from. Matchers that are not a :class:`~oetr.matchers.FeatureMatcher` match the crops as before, and a
:class:`~oetr.guidance.matching.WindowMatcher` shares keypoints itself.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from oetr.guidance.matching import Window, WindowMatcher, match_windows
from oetr.matchers import FeatureMatcher, Features, Matcher, Matches


def keeps_plain_resolution(window: Window, plain: Window) -> bool:
    """Whether guided ``window`` shows its pixels at the ``plain`` window's resolution: resized by plain's
    per-axis ratios, its pixels would make its output size, to the pixel (the rounding of either size)."""
    planned = np.array([window.width, window.height]) * plain.scale
    return bool(np.all(np.abs(planned - (window.out_width, window.out_height)) <= 1.0))


def match_on_plain(
    matcher: Matcher | WindowMatcher,
    image0: np.ndarray,
    image1: np.ndarray,
    windows: tuple[Window, Window],
    plain: Matches,
    plain_windows: tuple[Window, Window],
) -> Matches:
    """Match the guided ``windows`` of two RGB uint8 images ``(H, W, 3)``, reusing the ``plain`` result (matched
    on ``plain_windows``) where a window keeps its resolution; keypoints in the original images' pixels."""
    reused = [keeps_plain_resolution(w, p) for w, p in zip(windows, plain_windows, strict=True)]
    if isinstance(matcher, WindowMatcher) or not isinstance(matcher, FeatureMatcher) or not any(reused):
        return match_windows(matcher, image0, image1, windows)
    sides = []
    for k, image in enumerate((image0, image1)):
        if reused[k]:
            sides.append(_plain_side(matcher, image, windows[k], plain_windows[k], _image_features(plain, k)))
        else:
            found = matcher.extractor(windows[k].apply(image))
            found_xy = windows[k].to_image(found.keypoints)
            sides.append((found, found_xy, (windows[k].out_width, windows[k].out_height)))
    (f0, xy0, size0), (f1, xy1, size1) = sides
    return replace(matcher.match_features(f0, f1, size0, size1), kpts0=xy0, kpts1=xy1)


def _image_features(matches: Matches, k: int) -> Features | None:
    """Image ``k``'s keypoints (image pixels), descriptors and scores in ``matches``; ``None`` without descriptors."""
    keypoints, descriptors, scores = (
        (matches.kpts0, matches.descriptors0, matches.keypoint_scores0)
        if k == 0
        else (matches.kpts1, matches.descriptors1, matches.keypoint_scores1)
    )
    return None if descriptors is None else Features(keypoints, descriptors, scores)


def _plain_side(
    matcher: FeatureMatcher, image: np.ndarray, window: Window, plain: Window, features: Features | None
) -> tuple[Features, np.ndarray, tuple[int, int]]:
    """Plain's keypoints inside ``window`` in window pixels at ``plain``'s resolution, their image pixels, and
    the window's ``(W, H)`` at that resolution; ``features`` (image pixels) detected again when ``None``."""
    if features is None:
        found = matcher.extractor(plain.apply(image))
        features = Features(plain.to_image(found.keypoints), found.descriptors, found.scores)
    xy = features.keypoints
    inside = np.flatnonzero(window.holds(xy))
    scale = plain.scale
    at_plain = (xy[inside] - (window.x0, window.y0)) * scale
    scores = None if features.scores is None else features.scores[inside]
    size = (max(1, round(window.width * scale[0])), max(1, round(window.height * scale[1])))
    return Features(at_plain, features.descriptors[inside], scores), xy[inside], size
