"""The inputs of ``oetr evaluate``: SuperGlue and OETR-assets pairs files, shard samples and manifests."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.build.run import BuildSettings, run_build
from oetr.eval.ground_truth_files import OETR_ASSETS, SUPERGLUE, parse_pairs_file
from oetr.eval.inputs import BAD_SAMPLE, InputError, Skipped, open_pairs_file, open_shards, shard_pair
from oetr.eval.runner import EvaluationSettings, evaluate_pair_modes


@pytest.fixture(scope="module")
def records(synthetic_root, tmp_path_factory) -> list[dict]:
    """The records of a build of the two synthetic scenes."""
    out = tmp_path_factory.mktemp("input_shards")
    run_build(BuildSettings(source="synthetic", root=str(synthetic_root), pairs_per_scene=12), out, progress=False)
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


def superglue_line(record: dict, rot0: int = 0, rot1: int = 0) -> str:
    fields = [record["K0"], record["K1"], record["T_0to1"]]
    return f"{record['image0']} {record['image1']} {rot0} {rot1} " + " ".join(
        " ".join(f"{v:.12g}" for v in np.ravel(f)) for f in fields
    )


K_TEXT = "500 0 320 0 510 240 0 0 1"
T_TEXT = "1 0 0 0.5 0 1 0 0 0 0 1 0.1 0 0 0 1"


def test_parse_superglue_and_oetr_assets_lines(tmp_path):
    path = tmp_path / "superglue.txt"
    path.write_text(f"# name0 name1 rot0 rot1 K0 K1 T_0to1\n\na/x.jpg b/y.png 1 3 {K_TEXT} {K_TEXT} {T_TEXT}\n")
    fmt, (line,) = parse_pairs_file(path)
    assert fmt == SUPERGLUE and line.line == 3 and (line.name0, line.name1) == ("a/x.jpg", "b/y.png")
    assert (line.rotation0, line.rotation1) == (1, 3) and line.box0 is None and line.box1 is None
    np.testing.assert_array_equal(line.K1, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])
    np.testing.assert_array_equal(line.T_0to1[:3, 3], [0.5, 0, 0.1])

    path = tmp_path / "oetr.txt"
    path.write_text(f"x.jpg y.jpg {K_TEXT} {K_TEXT} {T_TEXT} 10 20 300 400.5 0 0 64 48\n" * 2)
    fmt, lines = parse_pairs_file(path)
    assert fmt == OETR_ASSETS and len(lines) == 2 and (lines[0].rotation0, lines[0].rotation1) == (0, 0)
    np.testing.assert_array_equal(lines[1].box0, [10, 20, 300, 400.5])
    np.testing.assert_array_equal(lines[1].box1, [0, 0, 64, 48])


SG = f"x.jpg y.jpg 0 0 {K_TEXT} {K_TEXT} {T_TEXT}"


@pytest.mark.parametrize(
    ("text", "where", "message"),
    [
        (f"{SG}\n{SG} 1\n", 2, "39 fields, expected 38 (superglue format"),
        (f"{SG}\nx.jpg y.jpg {K_TEXT} {K_TEXT} {T_TEXT} 0 0 8 8 0 0 8 8\n", 2, "44 fields, expected 38"),
        ("x.jpg y.jpg 0 0\n", 1, "4 fields; a SuperGlue line has 38"),
        (SG.replace(" 320 ", " abc ", 1), 1, "field 7 ('abc') is not a finite number"),
        (SG.replace(" 320 ", " nan ", 1), 1, "('nan') is not a finite number"),
        (SG.replace(" 0 0 ", " 0 5 ", 1), 1, "rotations must be 0, 1, 2 or 3"),
        (SG.replace(" 0 0 ", " 0.5 0 ", 1), 1, "rotations must be"),
        (SG.replace(K_TEXT, "500 0 320 0 510 240 0 1 1", 1), 1, "K0 is not a camera matrix"),
        (SG.replace(K_TEXT, "-500 0 320 0 510 240 0 0 1", 1), 1, "K0 is not a camera matrix"),
        (SG.replace(T_TEXT, "2 0 0 0.5 0 1 0 0 0 0 1 0.1 0 0 0 1"), 1, "T_0to1 is not a rigid transform"),
        (f"x.jpg y.jpg {K_TEXT} {K_TEXT} {T_TEXT} 10 20 5 40 0 0 8 8\n", 1, "box0 [10.0, 20.0, 5.0, 40.0] is not"),
    ],
)
def test_malformed_pairs_lines_name_file_and_line(tmp_path, text, where, message):
    path = tmp_path / "pairs.txt"
    path.write_text(text)
    with pytest.raises(InputError, match="^" + str(path).replace(".", r"\.") + f":{where}: ") as info:
        parse_pairs_file(path)
    assert message in str(info.value)


def test_empty_or_missing_ground_truth_files(tmp_path):
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(InputError, match="no pairs"):
        parse_pairs_file(tmp_path / "empty.txt")
    with pytest.raises(InputError, match="cannot read the pairs file"):
        parse_pairs_file(tmp_path / "missing.txt")


def test_superglue_rotations_keep_the_ground_truth_consistent(synthetic_root, records, tmp_path):
    """SIFT is rotation invariant: turned images must give as many epipolar-correct matches."""
    from oetr.matchers import make_matcher

    record = max(records, key=lambda r: r["overlap"])
    path = tmp_path / "pairs.txt"
    path.write_text("".join(superglue_line(record, *rot) + "\n" for rot in ((0, 0), (1, 3), (2, 1))))
    pairs = list(open_pairs_file(path, synthetic_root).pairs)
    assert [p.key for p in pairs] == [pairs[0].key, f"{pairs[0].key}_L2", f"{pairs[0].key}_L3"]
    assert pairs[1].image0.shape[:2] == pairs[0].image0.shape[1::-1]
    settings = EvaluationSettings(long_side=None)
    sift = make_matcher("sift")
    results = [evaluate_pair_modes(p, sift, ["none"], settings).modes["none"].result for p in pairs]
    upright = results[0]
    assert upright.num_correct >= 20 and upright.precision > 0.7
    for turned in results[1:]:
        assert turned.num_correct >= 0.8 * upright.num_correct and turned.precision > 0.8 * upright.precision


def test_bad_shard_samples_are_skipped(records):
    record = records[0]
    image = cv2.imencode(".jpg", np.zeros((record["size0"][1], record["size0"][0], 3), np.uint8))[1].tobytes()
    sample = {"__key__": record["key"], "meta.json": json.dumps(record).encode(), "image0.jpg": image}
    sample["image1.jpg"] = b"not a jpeg"
    skipped = shard_pair(sample)
    assert isinstance(skipped, Skipped) and skipped.reason == BAD_SAMPLE and "image1.jpg" in skipped.message
    no_boxes = {k: v for k, v in record.items() if k != "box1"}
    skipped = shard_pair({**sample, "meta.json": json.dumps(no_boxes).encode()})
    assert skipped.reason == BAD_SAMPLE and "lacks box1" in skipped.message
    assert shard_pair({**sample, "meta.json": b"{"}).reason == BAD_SAMPLE
    bad_size = {**record, "size0": 640}  # not a [W, H] pair: a bad sample, not an exception
    skipped = shard_pair({**sample, "meta.json": json.dumps(bad_size).encode()})
    assert isinstance(skipped, Skipped) and skipped.reason == BAD_SAMPLE


@pytest.mark.parametrize("splits", [{"val": {}}, {"val": {"shards": 3}}, ["val"]])
def test_malformed_manifests_are_input_errors(tmp_path, splits):
    (tmp_path / "manifest.json").write_text(json.dumps({"splits": splits}))
    with pytest.raises(InputError, match="manifest"):
        open_shards(tmp_path, "val")
