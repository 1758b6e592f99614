"""``oetr evaluate``: inputs (shards, SuperGlue and OETR-assets pairs files), the RANSAC threshold at the
matching resolution, outputs of every mode side by side, skips and one-line errors."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from datagen.build import BuildConfig, run_build
from oetr.cameras import Camera, PairGeometry, Pose
from oetr.cli import main
from oetr.eval_inputs import (
    UNREADABLE_IMAGE,
    Pair,
    Skipped,
)
from oetr.evaluate import (
    MODEL_INPUT,
    EvaluationSettings,
    evaluate_pair_modes,
    evaluate_pairs,
    original_pixel_threshold,
)
from oetr.guided import Window
from oetr.matchers import Matches
from oetr.model import OETR
from oetr.strecha import write_pairs_file

STRATA = ["[1,2)", "[2,3)", "[3,4)", "[4,inf)", "unknown"]
METRICS = {"pairs", "auc@5", "auc@10", "auc@20", "maa@10", "precision", "matching_score", "num_matches", "failures"}


@pytest.fixture(scope="module")
def build(synthetic_root, tmp_path_factory):
    """Shards of the two synthetic scenes (train: 9 pairs, val: 4), images stored at their source size."""
    out = tmp_path_factory.mktemp("eval_shards")
    run_build(BuildConfig(source="synthetic", root=str(synthetic_root), pairs_per_scene=12), out, progress=False)
    return out


@pytest.fixture(scope="module")
def records(build) -> list[dict]:
    return [json.loads(line) for line in (build / "pairs.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("eval_ckpt") / "small.ckpt"
    OETR("small").save_checkpoint(path)
    return path


def _numbers(matrix) -> str:
    return " ".join(f"{v:.12g}" for v in np.ravel(matrix))


def oetr_assets_line(record: dict) -> str:
    """A datagen pair record as a line of the OETR-assets format."""
    fields = [record["K0"], record["K1"], record["T_0to1"], record["box0"], record["box1"]]
    return f"{record['image0']} {record['image1']} " + " ".join(_numbers(f) for f in fields)


def superglue_line(record: dict, rot0: int = 0, rot1: int = 0) -> str:
    fields = [record["K0"], record["K1"], record["T_0to1"]]
    return f"{record['image0']} {record['image1']} {rot0} {rot1} " + " ".join(_numbers(f) for f in fields)


# --- End to end ------------------------------------------------------------------------------------


def test_cli_compares_every_mode_on_shards(build, records, checkpoint, tmp_path, capsys):
    out = tmp_path / "eval"
    modes = ["none", "gt", "model", "matches"]
    args = [
        "evaluate",
        "--shards",
        str(build),
        "--split",
        "train",
        "--overlap",
        "none,gt",
        "--overlap",
        "model,matches",
    ]
    args += ["--checkpoint", str(checkpoint), "--long-side", "320", "--max-pairs", "4", "--match-pictures", "2"]
    assert main([*args, "--matches-long-side", "200", "--out", str(out), "-q"]) == 0
    printed = capsys.readouterr().out

    report = json.loads((out / "report.json").read_text())
    assert report["overlap_modes"] == modes and list(report["modes"]) == modes
    assert report["settings"]["matches"]["long_side"] == 200 and report["settings"]["matches"]["matcher"] == "sift"
    assert report["pairs"] == 4 and report["skipped"]["count"] == 0
    assert report["settings"]["matcher"] == "sift" and report["settings"]["long_side"] == 320
    for summary in report["modes"].values():
        assert set(summary) >= METRICS and summary["pairs"] == 4 and summary["seconds_per_pair"] > 0
        assert list(summary["strata"]) == STRATA
        assert sum(s["pairs"] for s in summary["strata"].values()) == 4 and summary["strata"]["unknown"]["pairs"] == 0
        assert all(set(s) >= METRICS for s in summary["strata"].values())
    assert report["modes"]["none"]["paths"] == {"plain": 4}

    lines = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    assert [line["mode"] for line in lines] == modes * 4
    truth = {r["key"]: r for r in records}
    for line in lines:
        record = truth[line["key"]]
        assert line["image0"] == record["image0"] and line["scale_ratio"] == pytest.approx(record["scale_ratio"], 1e-3)
        assert {"error_pose", "precision", "matching_score", "path", "windows", "seconds", "stratum"} <= set(line)
        if line["mode"] == "none":
            assert line["box0"] is None and line["path"] == "plain"
        elif line["mode"] == "gt":
            np.testing.assert_allclose(line["box0"], record["box0"], atol=0.01)
            np.testing.assert_allclose(line["box1"], record["box1"], atol=0.01)
        else:
            assert len(line["box0"]) == 4 and line["path"] != "plain"

    markdown = (out / "report.md").read_text()
    assert "| overlap | pairs | AUC@5 | AUC@10 | AUC@20 | mAA@10 | P | MS | matches | guided | s/pair |" in markdown
    assert all(f"| {mode} | 4 |" in markdown for mode in modes)
    assert "| overlap | [1,2) (" in markdown and "unknown" not in markdown  # every pair has boxes
    assert markdown.splitlines()[0] in printed
    curves = cv2.imread(str(out / "pose_error.png"))
    assert curves is not None and curves.std() > 0
    pictures = sorted(p.name for p in (out / "matches").iterdir())
    assert pictures == sorted(f"{line['key']}_{line['mode']}.png" for line in lines[:8])
    assert cv2.imread(str(out / "matches" / pictures[0])) is not None


def test_unreadable_image_is_skipped_and_counted(synthetic_root, records, tmp_path, capsys):
    images = tmp_path / "images"
    for record in records[:3]:
        for name in (record["image0"], record["image1"]):
            (images / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(synthetic_root / name, images / name)
    broken = records[1]["image1"]
    (images / broken).write_bytes(b"truncated")
    (tmp_path / "pairs.txt").write_text("".join(oetr_assets_line(r) + "\n" for r in records[:3]))
    args = ["evaluate", "--pairs", str(tmp_path / "pairs.txt"), "--images", str(images), "--overlap", "none,gt"]
    assert main([*args, "--out", str(tmp_path / "out"), "--long-side", "256", "--match-pictures", "0", "-q"]) == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["pairs"] == 2 and report["skipped"]["count"] == 1
    assert report["skipped"]["reasons"] == {UNREADABLE_IMAGE: 1} and broken in report["skipped"]["pairs"][0]["message"]
    assert "1 skipped (1 unreadable-image)" in capsys.readouterr().out
    assert report["modes"]["gt"]["strata"]["unknown"]["pairs"] == 0  # OETR-assets lines carry boxes


def test_cli_errors_are_one_line(build, records, checkpoint, synthetic_root, tmp_path, capsys):
    good, bad = tmp_path / "good.txt", tmp_path / "bad.txt"
    good.write_text(superglue_line(records[0]) + "\n")
    bad.write_text(superglue_line(records[0]) + "\n" + superglue_line(records[1]).rsplit(" ", 1)[0] + "\n")
    (tmp_path / "nowhere.txt").write_text(superglue_line({**records[0], "image0": "a.jpg", "image1": "b.jpg"}) + "\n")
    (tmp_path / "notes.ckpt").write_text("not a checkpoint")
    pairs = ["--pairs", str(good), "--images", str(synthetic_root)]
    runs = {
        "bad.txt:2: 37 fields, expected 38": ["--pairs", str(bad), "--images", str(synthetic_root)],
        "images named in": ["--pairs", str(tmp_path / "nowhere.txt"), "--images", str(synthetic_root)],
        "--pairs needs --images": ["--pairs", str(good)],
        "no such images folder": ["--pairs", str(good), "--images", str(tmp_path / "none")],
        "--overlap gt needs ground-truth boxes": [*pairs, "--overlap", "gt"],
        "--matches-long-side must be at least 32": [*pairs, "--overlap", "matches", "--matches-long-side", "8"],
        "not a PyTorch checkpoint": [*pairs, "--overlap", "model", "--checkpoint", str(tmp_path / "notes.ckpt")],
        "only used by --overlap model": [*pairs, "--checkpoint", str(checkpoint)],
        "not a datagen build folder": ["--shards", str(tmp_path)],
        "no 'test' split": ["--shards", str(build), "--split", "test"],
        "no shard file or build folder matches": ["--shards", str(tmp_path / "*.tar")],
        "--split goes with --shards on a build folder": ["--shards", str(tmp_path / "*.tar"), "--split", "val"],
        "the RANSAC threshold must be positive": [*pairs, "--ransac-threshold", "0"],
    }
    for message, args in runs.items():
        assert main(["evaluate", *args, "--out", str(tmp_path / "out"), "-q"]) == 2, message
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err


def test_a_first_pass_without_its_weights_fails_before_any_work(records, synthetic_root, tmp_path, capsys, monkeypatch):
    import importlib.metadata

    def not_installed(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr("oetr.wheels.importlib.metadata.distribution", not_installed)
    good = tmp_path / "good.txt"
    good.write_text(superglue_line(records[0]) + "\n")
    args = ["--pairs", str(good), "--images", str(synthetic_root), "--overlap", "matches", "--matches-matcher", "disk"]
    assert main(["evaluate", *args, "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "wheel is not installed" in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


# --- Inputs ----------------------------------------------------------------------------------------

# --- Evaluation ------------------------------------------------------------------------------------


def test_ransac_threshold_is_converted_from_the_matching_resolution():
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 480], [0, 0, 1]])
    assert original_pixel_threshold(1.0, K, K, (0.5, 0.5), (0.5, 0.5)) == pytest.approx(2.0)
    assert original_pixel_threshold(1.5, K, K, (1, 1), (1, 1)) == pytest.approx(1.5)
    # Different cameras and resize ratios: the threshold over the mean focal length (what RANSAC
    # divides by) equals the threshold at the matching resolution over the resized mean focal length.
    K1 = np.array([[600.0, 0, 300], [0, 640.0, 200], [0, 0, 1]])
    converted = original_pixel_threshold(1.0, K, K1, (0.5, 0.5), (1.0, 0.9))
    assert converted / np.mean([1000, 1000, 600, 640]) == pytest.approx(1.0 / np.mean([500, 500, 600, 576]))


class _GridMatcher:
    """25 matched keypoints in whatever it is given (a grid, and the grid displaced unevenly)."""

    def match(self, image0, image1) -> Matches:
        k = np.stack(np.meshgrid(np.arange(5) * 7 + 4.5, np.arange(5) * 5 + 3.5), -1).reshape(-1, 2)
        return Matches(k, k + 3 + np.sin(k), np.repeat(np.arange(25)[:, None], 2, 1), np.ones(25))


def _pair(width=1296, height=968) -> Pair:
    K = np.array([[1160.0, 0, width / 2], [0, 1160.0, height / 2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [1.0, 0, 0]
    image = np.zeros((height, width, 3), np.uint8)
    box = np.array([100.0, 100, 700, 600])
    camera = Camera(K, width, height)
    return Pair("p", "a", "b", image, image, PairGeometry(camera, camera, Pose(T)), box, box)


def test_every_mode_gets_the_threshold_of_the_plain_resolution(monkeypatch):
    seen = []

    def evaluate_pair(*args, ransac_threshold, **kwargs):
        seen.append((kwargs["path"], ransac_threshold))
        from oetr.metrics import evaluate_pair as real

        return real(*args, ransac_threshold=ransac_threshold, **kwargs)

    monkeypatch.setattr("oetr.evaluate.evaluate_pair", evaluate_pair)
    settings = EvaluationSettings(long_side=640, ransac_threshold=1.0, min_matches=0)
    outcome = evaluate_pair_modes(_pair(), _GridMatcher(), ["none", "gt"], settings)
    scale = Window.whole(1296, 968, 640).scale  # (640 / 1296, 478 / 968)
    expected = 1160 * 4 / (2 * 1160 * (scale[0] + scale[1]))
    assert seen == [("plain", pytest.approx(expected)), ("guided", pytest.approx(expected))]
    assert outcome.modes["gt"].matched.windows[0].width == 600 and outcome.modes["none"].box0 is None


def test_pairs_the_model_cannot_take_are_skipped():
    class TooSmall:
        def predict(self, image0, image1, color, **settings):
            raise ValueError("image is 20x20: both sides must be at least the network stride (32 px)")

    stream = [Skipped("x", UNREADABLE_IMAGE, "x: not a decodable image"), _pair(64, 48)]
    items = list(evaluate_pairs(stream, _GridMatcher(), ["none", "model"], EvaluationSettings(), TooSmall()))
    assert [i.reason for i in items] == [UNREADABLE_IMAGE, MODEL_INPUT] and "network stride" in items[1].message


# --- Real data (../shared/data; skipped when absent) -------------------------------------------------


@pytest.mark.shared_data
def test_scannet_sample_plain(shared_data, tmp_path):
    root = shared_data / "scannet_sample"
    out = tmp_path / "scannet"
    args = ["evaluate", "--pairs", str(root / "pairs_with_gt.txt"), "--images", str(root / "images")]
    assert main([*args, "--overlap", "none", "--out", str(out), "--match-pictures", "1", "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    none = report["modes"]["none"]
    assert report["pairs"] == 15 and report["skipped"]["count"] == 0
    assert none["strata"]["unknown"]["pairs"] == 15  # SuperGlue lines have no boxes
    # Observed (SIFT, 640 px, RANSAC 1 px): AUC@5/10/20 0.0/0.0/0.0, precision 14.6 %, 21 matches a pair:
    # these are hard wide-baseline indoor pairs for SIFT (DISK+LightGlue: 4.2/8.0/13.1, precision 41 %).
    assert none["precision"] > 0.08 and none["num_matches"] > 10


@pytest.mark.shared_data
def test_megadepth_sample_plain_and_guided_by_depth_boxes(shared_data, tmp_path):
    import h5py

    from oetr.visibility import depth_overlap

    root = shared_data / "megadepth_sample"
    info = np.load(root / "sample.npz", allow_pickle=True)  # pickled scene_info: trusted shared data
    i, j = 1474, 1462  # the two shipped images (../shared/data/README.md)
    K0, K1 = info["intrinsics"][i], info["intrinsics"][j]
    T_0to1 = info["poses"][j] @ np.linalg.inv(info["poses"][i])
    depths = [h5py.File(root / info["depth_paths"][k], "r")["depth"][()] for k in (i, j)]  # image-sized
    *_, box0, box1 = depth_overlap(depths[0], K0, depths[1], K1, T_0to1, rel_tol=0.02, stride=2)
    line = [info["image_paths"][i], info["image_paths"][j], *(_numbers(m) for m in (K0, K1, T_0to1, box0, box1))]
    (tmp_path / "pairs.txt").write_text(" ".join(line) + "\n")
    out = tmp_path / "megadepth"
    args = ["evaluate", "--pairs", str(tmp_path / "pairs.txt"), "--images", str(root), "--overlap", "none,gt"]
    assert main([*args, "--out", str(out), "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    none, gt = report["modes"]["none"], report["modes"]["gt"]
    # Observed (SIFT, 640 px, scale ratio 3.0): matches 217 -> 626, precision 88.0 -> 98.2 %, matching
    # score 9.7 -> 32.0 %, pose error 1.8 -> 1.2 degrees (AUC@10 91.2 -> 94.0).
    assert gt["strata"]["[2,3)"]["pairs"] == 1 and gt["paths"] == {"guided": 1}
    assert gt["num_matches"] > 2 * none["num_matches"] and gt["precision"] > none["precision"] + 0.05
    assert gt["matching_score"] > 2 * none["matching_score"]
    assert none["auc@20"] > 0.8 and gt["auc@20"] > 0.8


@pytest.mark.slow
@pytest.mark.shared_data
def test_strecha_ground_truth_as_a_superglue_pairs_file(shared_data, tmp_path):
    """Strecha's cameras -> a SuperGlue pairs file of consecutive views -> ``oetr evaluate``."""
    root = shared_data / "strecha"
    write_pairs_file(root, tmp_path / "strecha.txt")
    out = tmp_path / "strecha"
    args = ["evaluate", "--pairs", str(tmp_path / "strecha.txt"), "--images", str(root), "--long-side", "1024"]
    assert main([*args, "--overlap", "none", "--out", str(out), "--match-pictures", "1", "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    none = report["modes"]["none"]
    # Observed (SIFT, 1024 px): AUC@5/10/20 0.912/0.956/0.978, mAA@10 0.994, precision 0.979, 1179 matches.
    assert report["pairs"] == 17 and report["skipped"]["count"] == 0
    assert none["auc@5"] > 0.8 and none["precision"] > 0.9
