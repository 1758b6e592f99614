"""The match cache's image keys: digests of the encoded bytes and the turns applied to them, so that a
re-run whose every entry is cached decodes nothing, and a changed, turned or damaged image is a miss
(and a damaged one the same counted skip as without a cache)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import oetr.eval.ground_truth_files
from oetr.data.records import IMAGE_FIELDS, META_FIELD
from oetr.data.shard_samples import SkipLog
from oetr.eval.cache import MatchCache
from oetr.eval.inputs import BAD_SAMPLE, UNREADABLE_IMAGE, Pair, Skipped, open_pairs_file, shard_pair
from oetr.eval.pair_stream import UndecodableError
from oetr.eval.runner import EvaluationSettings, evaluate_pairs, run_evaluation
from oetr.matchers import make_matcher

K = "100 0 80 0 100 60 0 0 1"
T = "1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1"


def _write_images(folder, names=("a.png", "b.png", "c.png")) -> None:
    rng = np.random.default_rng(0)
    for name in names:
        texture = cv2.resize(rng.integers(0, 256, (30, 40, 3), np.uint8), (160, 120), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(folder / name), texture)


def _pairs_file(folder, *lines: tuple[str, str, int, int]):
    path = folder / "pairs.txt"
    path.write_text("".join(f"{a} {b} {r0} {r1} {K} {K} {T}\n" for a, b, r0, r1 in lines))
    return path


@pytest.fixture
def decodes(monkeypatch) -> list[int]:
    """Counts the images the pairs-file reader decodes."""
    calls, real = [], oetr.eval.ground_truth_files.decode_image_file

    def counted(*args, **settings):
        calls.append(1)
        return real(*args, **settings)

    monkeypatch.setattr(oetr.eval.ground_truth_files, "decode_image_file", counted)
    return calls


def _evaluate(tmp_path, pairs, out: str, pictures: int = 0) -> tuple[dict, list[dict]]:
    report = run_evaluation(
        open_pairs_file(pairs, tmp_path),
        make_matcher("sift", max_keypoints=256),
        ["none"],
        tmp_path / out,
        EvaluationSettings(long_side=None),
        match_pictures=pictures,
        progress=False,
        cache=MatchCache(tmp_path / "cache"),
    )
    lines = [json.loads(line) for line in (tmp_path / out / "pairs.jsonl").read_text().splitlines()]
    return report, [{k: v for k, v in line.items() if k != "cached"} for line in lines]


def test_a_cached_rerun_decodes_no_image_but_those_it_draws(tmp_path, decodes):
    _write_images(tmp_path)
    pairs = _pairs_file(tmp_path, ("a.png", "b.png", 0, 0), ("b.png", "c.png", 0, 0))
    first, first_lines = _evaluate(tmp_path, pairs, "first")
    assert len(decodes) == 4 and first["cache"]["misses"] == 2
    decodes.clear()
    second, second_lines = _evaluate(tmp_path, pairs, "second")
    assert not decodes and second["cache"]["hits"] == 2 and second["cache"]["misses"] == 0
    assert second["modes"] == first["modes"] and second_lines == first_lines
    _evaluate(tmp_path, pairs, "drawn", pictures=1)
    assert len(decodes) == 2 and len(list((tmp_path / "drawn" / "matches").glob("*.png"))) == 1


def test_the_key_follows_the_bytes_and_the_turns_not_the_file_name(tmp_path):
    _write_images(tmp_path)
    (tmp_path / "copy.png").write_bytes((tmp_path / "a.png").read_bytes())
    pairs = _pairs_file(tmp_path, ("a.png", "b.png", 0, 0), ("copy.png", "b.png", 0, 0), ("a.png", "b.png", 1, 0))
    upright, copied, turned = open_pairs_file(pairs, tmp_path).pairs
    assert upright.digest == copied.digest and turned.digest != upright.digest
    assert turned.sizes == ((120, 160), (160, 120)) and turned.image0.shape == (160, 120, 3)
    image = cv2.imread(str(tmp_path / "a.png"))
    image[0, 0] ^= 1  # one pixel: other bytes, another key
    cv2.imwrite(str(tmp_path / "a.png"), image)
    changed = next(iter(open_pairs_file(pairs, tmp_path).pairs))
    assert changed.digest != upright.digest


def _sample(image0: bytes, image1: bytes, size: tuple[int, int]) -> dict:
    """A raw shard sample of two encoded images of ``size`` (W, H), with a minimal valid record."""
    eye = np.eye(3).tolist()
    record = {"key": "s", "scene": "t", "split": "val", "image0": "a.jpg", "image1": "b.jpg", "gt": "sparse"}
    record |= {"size0": list(size), "size1": list(size), "K0": eye, "K1": eye, "T_0to1": np.eye(4).tolist()}
    record |= {"box0": [0, 0, 9, 9], "box1": [0, 0, 9, 9], "overlap0": 1, "overlap1": 1, "overlap": 1, "scale_ratio": 1}
    return {"__key__": "s", META_FIELD: json.dumps(record).encode(), IMAGE_FIELDS[0]: image0, IMAGE_FIELDS[1]: image1}


def test_shard_samples_are_keyed_on_their_image_bytes():
    images = [cv2.imencode(".jpg", np.full((30, 40, 3), v, np.uint8))[1].tobytes() for v in (0, 200)]
    sample = _sample(*images, (40, 30))
    pair = shard_pair(sample)
    if isinstance(pair, Skipped):  # a record written by hand: say what the reader refused
        pytest.fail(pair.message)
    swapped = shard_pair(_sample(images[1], images[0], (40, 30)))
    assert pair.sizes == ((40, 30), (40, 30)) and swapped.digest != pair.digest
    assert pair.image1.mean() == pytest.approx(200, abs=2) and shard_pair(sample).digest == pair.digest


def test_an_image_damaged_after_a_cached_run_is_a_counted_skip(tmp_path):
    _write_images(tmp_path)
    pairs = _pairs_file(tmp_path, ("a.png", "b.png", 0, 0), ("b.png", "c.png", 0, 0))
    _evaluate(tmp_path, pairs, "first")
    (tmp_path / "c.png").write_bytes(b"truncated")
    report, _ = _evaluate(tmp_path, pairs, "second")
    assert report["pairs"] == 1 and report["skipped"]["reasons"] == {UNREADABLE_IMAGE: 1}
    assert report["skipped"]["pairs"][0]["message"] == f"{tmp_path / 'c.png'}: not a decodable image"
    assert report["cache"]["hits"] == 1 and report["cache"]["misses"] == 0


def test_images_whose_header_passes_but_that_do_not_decode_are_skips(tmp_path, monkeypatch):
    """The header is read with the pair, the pixels only when matched: a failure then skips the pair with
    the reason and message of the input, without a cache too."""
    _write_images(tmp_path)
    pairs = _pairs_file(tmp_path, ("a.png", "b.png", 0, 0))
    (pair,) = open_pairs_file(pairs, tmp_path).pairs
    monkeypatch.setattr(cv2, "imdecode", lambda *args: None)  # the pixels fail, not the header
    assert isinstance(pair, Pair) and pair.sizes == ((160, 120), (160, 120))
    with pytest.raises(UndecodableError):
        pair.images()
    (skipped,) = evaluate_pairs([pair], make_matcher("sift"), ["none"], EvaluationSettings())
    assert skipped == Skipped(pair.key, UNREADABLE_IMAGE, f"{tmp_path / 'a.png'}: not a decodable image")

    monkeypatch.undo()
    monkeypatch.setattr("oetr.data.shard_samples.decode_image", lambda data, **settings: None)
    image = (tmp_path / "a.png").read_bytes()
    sample = _sample(image, image, (160, 120))
    skips = SkipLog("test shard")
    (skipped,) = evaluate_pairs([shard_pair(sample, skips=skips)], make_matcher("sift"), ["none"], EvaluationSettings())
    assert (
        skipped.reason == BAD_SAMPLE
        and skipped.message == "sample s: image0.jpg is missing, undecodable or not 160x120"
    )
    assert skips.counts == {BAD_SAMPLE: 1}  # logged as the reader logs the samples it refuses
