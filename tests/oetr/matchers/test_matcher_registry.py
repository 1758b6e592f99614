"""The matcher registry: a new matcher is one builder and one :data:`oetr.matchers.MATCHERS` entry, and
``oetr match`` takes it by name."""

from __future__ import annotations

import json

import cv2
import pytest
from matching_pairs import zoom_pair

from oetr.cli.main import main
from oetr.matchers import MATCHERS, FeatureMatcher, MatcherEntry, make_matcher
from oetr.matchers.nearest import NearestNeighbour
from oetr.matchers.opencv import SIFT


def _loose_sift(options) -> FeatureMatcher:
    """A throwaway matcher: SIFT with a looser ratio test."""
    return FeatureMatcher(SIFT(options.max_keypoints), NearestNeighbour("l2", 0.95))


@pytest.fixture
def loose(monkeypatch):
    monkeypatch.setitem(MATCHERS, "loose-sift", MatcherEntry(_loose_sift, 300))


def test_a_new_matcher_is_one_entry(loose, tmp_path, capsys):
    matcher = make_matcher("loose-sift")
    assert matcher.settings["name"] == "loose-sift" and matcher.settings["max_keypoints"] == 300
    assert matcher.settings["matching"]["ratio"] == 0.95
    image0, image1, _ = zoom_pair(factor=2)
    images = tmp_path / "images"
    images.mkdir()
    for name, image in (("a.png", image0), ("b.png", image1)):
        cv2.imwrite(str(images / name), image[..., ::-1])
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    out = tmp_path / "match"
    argv = ["match", "--images", str(images), "--pairs", str(tmp_path / "pairs.txt"), "--out", str(out)]
    assert main([*argv, "--overlap", "none", "--matcher", "loose-sift", "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["settings"]["matcher"]["name"] == "loose-sift" and summary["per_pair"][0]["matches"] > 20
    assert summary["detected"]["max"] <= 300  # the entry's default budget
