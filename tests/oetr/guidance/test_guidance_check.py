"""The per-pair decision between guided and plain matching (oetr.guidance.check) on constructed cases:
a small region of one image seen large in the other (guidance must win), and a box that cuts the
overlap in half (guidance must not be taken)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from matching_pairs import texture

from oetr.guidance.check import (
    FALLBACK_COVER,
    FALLBACK_PLAIN_BETTER,
    KEPT_PLAIN_ENOUGH,
    GuidanceCheck,
    Verified,
    checked_match,
)
from oetr.guidance.matching import FALLBACK_DEGENERATE, GUIDED, Window
from oetr.matchers import Matches, make_matcher


def _never_called():
    raise AssertionError("the boxes were estimated although plain matching was enough")


def test_covered_cells_and_verification_units():
    check = GuidanceCheck(grid=4)
    plain = (Window.whole(400, 200, 200), Window.whole(400, 200, 200))  # both shown at 200 x 100
    # An 8 x 4 grid of points every 50 original pixels (25 shown), image 1 = image 0 shifted by (8, 4):
    # a homography explains them all, so every one is verified. Shown at half size, the points of
    # image 0 lie at 12.5 + 25 k px: two columns of points per 50-px cell of the 4 x 4 grid and one
    # row per 25-px row of it, so they fill its 16 cells; those of image 1, shifted by (4, 2) px, too.
    xy = np.stack(np.meshgrid(25 + 50 * np.arange(8), 25 + 50 * np.arange(4)), -1).reshape(-1, 2).astype(float)
    index = np.repeat(np.arange(32)[:, None], 2, 1)
    assert check.verify(Matches(xy, xy + np.array([8, 4]), index, np.ones(32)), plain) == Verified(32, 32)
    left = xy[:, 0] < 200  # the left half: 16 points in 2 of the 4 columns
    m = Matches(xy[left], xy[left] + np.array([8, 4]), index[:16], np.ones(16))
    assert check.verify(m, plain) == Verified(16, 16)
    m = Matches(xy[:5], xy[:5], index[:5], np.ones(5))
    assert check.verify(m, plain) == Verified(0, 0)  # fewer than 8 matches: nothing verified


def test_changes_tells_crops_from_the_whole_images():
    check = GuidanceCheck(min_change=0.1)
    plain = (Window.whole(640, 480, 640), Window.whole(640, 480, 640))
    assert not check.changes(plain, plain)
    nearly = (Window(0, 0, 640, 460, 640, 460), plain[1])  # 4 % cut off, same scale
    assert not check.changes(nearly, plain)
    half = (Window(0, 0, 320, 480, 320, 480), plain[1])
    assert check.changes(half, plain)
    zoomed = (plain[0], Window(0, 0, 640, 480, 800, 600))  # the whole image, enlarged 1.25 x
    assert check.changes(zoomed, plain)


def test_guidance_wins_where_a_small_region_is_seen_large_in_the_other_image():
    # Image 0: a 2560 x 1920 photo-like texture; image 1: its 640 x 480 window at `offset`, at the
    # same resolution. Plain matching at 640 px shrinks image 0 four times (the window becomes
    # 160 x 120 px); guided matching crops the window out of image 0 at its native resolution.
    tex = texture(np.random.default_rng(5), 2560)[:1920]
    offset = np.array([1200, 700])
    image0, image1 = tex, np.ascontiguousarray(tex[700:1180, 1200:1840])
    boxes = (np.r_[offset, offset + np.array([640, 480])].astype(float), np.array([0, 0, 640, 480.0]))
    sift = make_matcher("sift", max_keypoints=2048)
    result, used = checked_match(sift, image0, image1, lambda: boxes, GuidanceCheck(), long_side=640)
    assert result.path == GUIDED, result.reason
    g, p = result.verified["guided"], result.verified["plain"]
    assert g["cells"] > 2 * p["cells"] and g["inliers"] > 2 * p["inliers"] and used is boxes
    assert f"guided {g['inliers']} vs plain {p['inliers']} verified inliers" in result.reason
    # The chosen keypoints are the true correspondences, in the original pixels.
    error = np.linalg.norm(result.matches.mkpts0 - offset - result.matches.mkpts1, axis=1)
    assert (error < 2).mean() > 0.9 and len(error) >= 200


@pytest.fixture(scope="module")
def shifted_pair():
    """A 480 x 360 texture and the same texture moved by a small homography: plain matching works."""
    image0 = texture(np.random.default_rng(3), 512)[:360, :480]
    H = np.array([[1.0, 0.02, 12.0], [-0.01, 1.0, 6.0], [0.0, 0.0, 1.0]])
    image1 = cv2.warpPerspective(image0, H, (480, 360), borderMode=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(image0), image1


def test_guidance_is_not_taken_for_a_box_that_cuts_the_overlap_in_half(shifted_pair):
    image0, image1 = shifted_pair
    sift = make_matcher("sift")
    half = (np.array([0, 0, 240, 360.0]), np.array([0, 0, 240, 360.0]))
    # Plain matching already works: kept, and the boxes are never estimated.
    result, boxes = checked_match(sift, image0, image1, _never_called, GuidanceCheck())
    assert result.path == KEPT_PLAIN_ENOUGH and boxes == (None, None)
    assert result.windows == (Window.whole(480, 360), Window.whole(480, 360))
    assert result.verified["plain"]["inliers"] >= 100 and "guided" not in result.verified
    # Compared (plain_enough 0): the halves verify fewer cells, so the plain result is kept.
    result, _ = checked_match(sift, image0, image1, lambda: half, GuidanceCheck(plain_enough=0))
    assert result.path == FALLBACK_PLAIN_BETTER, result.reason
    g, p = result.verified["guided"], result.verified["plain"]
    assert g["cells"] < 0.75 * p["cells"]
    assert result.windows == (Window.whole(480, 360), Window.whole(480, 360))  # the plain result itself


def test_boxes_that_change_nothing_or_are_degenerate_keep_plain(shifted_pair):
    image0, image1 = shifted_pair
    check = GuidanceCheck(plain_enough=0)

    class Counting:
        calls = 0

        def match(self, a, b):
            Counting.calls += 1
            return make_matcher("sift").match(a, b)

    whole = (np.array([0, 0, 480, 360.0]), np.array([2, 0, 480, 355.0]))
    result, _ = checked_match(Counting(), image0, image1, lambda: whole, check)
    assert result.path == FALLBACK_COVER and Counting.calls == 1  # matched once: plain
    result, _ = checked_match(Counting(), image0, image1, lambda: (None, whole[1]), check)
    assert result.path == FALLBACK_DEGENERATE and Counting.calls == 2


def test_check_refuses_meaningless_thresholds():
    for bad in ({"plain_enough": -1}, {"min_change": 1.0}, {"threshold": 0.0}, {"min_gain": -0.5}):
        with pytest.raises(ValueError, match="invalid guidance check"):
            GuidanceCheck(**bad)
