"""``oetr evaluate``: inputs (shards, SuperGlue and OETR-assets pairs files), the RANSAC threshold at the
matching resolution, outputs of every mode side by side, the match cache, the estimator sweep, skips
and one-line errors."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch
from failing_disks import full_disk, read_only

from datagen.build.run import BuildSettings, run_build
from oetr.cli.main import main
from oetr.eval.cache import MatchCache
from oetr.eval.inputs import (
    UNREADABLE_IMAGE,
    Pair,
    PairInput,
    Skipped,
    open_shards,
)
from oetr.eval.metrics import pose_auc
from oetr.eval.report import sweep_summary
from oetr.eval.runner import EvaluationSettings, evaluate_pair_modes, evaluate_pairs, run_evaluation
from oetr.eval.strecha import write_pairs_file
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.guidance.check import GuidanceCheck
from oetr.guidance.matching import Window
from oetr.guidance.modes import MODEL_INPUT, OVERLAP_MODES, OverlapSources, check_modes
from oetr.matchers import Matches, make_matcher
from oetr.model import OETR

STRATA = ["[1,2)", "[2,3)", "[3,4)", "[4,inf)", "unknown"]
METRICS = {"pairs", "auc@5", "auc@10", "auc@20", "maa@10", "precision", "matching_score", "num_matches", "failures"}


@pytest.fixture(scope="module")
def build(synthetic_root, tmp_path_factory):
    """Shards of the two synthetic scenes (train: 9 pairs, val: 4), images stored at their source size."""
    out = tmp_path_factory.mktemp("eval_shards")
    run_build(BuildSettings(source="synthetic", root=str(synthetic_root), pairs_per_scene=12), out, progress=False)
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
    # --plain-enough 0: the model's boxes on every pair, whatever plain matching verifies
    args += ["--plain-enough", "0"]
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
        "--matches-long-side must be in 32..8192 px": [*pairs, "--overlap", "matches", "--matches-long-side", "8"],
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

    monkeypatch.setattr("oetr.utils.wheels.importlib.metadata.distribution", not_installed)
    good = tmp_path / "good.txt"
    good.write_text(superglue_line(records[0]) + "\n")
    args = ["--pairs", str(good), "--images", str(synthetic_root), "--overlap", "matches", "--matches-matcher", "disk"]
    assert main(["evaluate", *args, "--out", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "wheel is not installed" in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


# --- Evaluation ------------------------------------------------------------------------------------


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
    from oetr.eval.runner import make_estimator as real

    def make_estimator(name):
        estimator = real(name)

        def recording(x0, x1, threshold):
            seen.append(threshold)
            return estimator(x0, x1, threshold)

        return recording

    monkeypatch.setattr("oetr.eval.runner.make_estimator", make_estimator)
    settings = EvaluationSettings(long_side=640, ransac_threshold=1.0, min_matches=0)
    outcome = evaluate_pair_modes(_pair(), _GridMatcher(), ["none", "gt"], settings)
    scale = Window.whole(1296, 968, 640).scale  # (640 / 1296, 478 / 968)
    expected = 2 / (1160 * (scale[0] + scale[1]))  # 1 px over the mean focal length of the resized cameras
    assert seen == [pytest.approx(expected, rel=1e-15)] * 2
    assert [o.result.path for o in outcome.modes.values()] == ["plain", "guided"]
    assert outcome.modes["gt"].matched.windows[0].width == 600 and outcome.modes["none"].box0 is None


def test_pairs_the_model_cannot_take_are_skipped():
    class TooSmall:
        def predict(self, image0, image1, color, **settings):
            raise ValueError("image is 20x20: both sides must be at least the network stride (32 px)")

    stream = [Skipped("x", UNREADABLE_IMAGE, "x: not a decodable image"), _pair(64, 48)]
    sources = OverlapSources(model=TooSmall())
    items = list(evaluate_pairs(stream, _GridMatcher(), ["none", "model"], EvaluationSettings(), sources))
    assert [i.reason for i in items] == [UNREADABLE_IMAGE, MODEL_INPUT] and "network stride" in items[1].message


# --- The match cache and the estimator sweep -------------------------------------------------------


class _CountingSIFT:
    """SIFT that counts its calls; its settings (what the cache keys on) are those of ``make_matcher``."""

    def __init__(self, max_keypoints: int = 512):
        self.sift = make_matcher("sift", max_keypoints=max_keypoints)
        self.settings = self.sift.settings
        self.calls = 0

    def match(self, image0, image1) -> Matches:
        self.calls += 1
        return self.sift.match(image0, image1)


def _run(build, out, matcher, modes, cache, **settings):
    settings = EvaluationSettings(long_side=256, **settings)
    report = run_evaluation(
        open_shards(build, "val"), matcher, modes, out, settings, cache=cache, progress=False, match_pictures=0
    )
    lines = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    return report, lines


def _figures(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in line.items() if k != "cached"} for line in lines]


class _StoppedSIFT(_CountingSIFT):
    """SIFT interrupted at its ``stop_at``-th call, as Ctrl-C (or SIGTERM) would stop it."""

    def __init__(self, stop_at: int):
        super().__init__()
        self.stop_at = stop_at

    def match(self, image0, image1) -> Matches:
        if self.calls + 1 >= self.stop_at:
            raise KeyboardInterrupt
        return super().match(image0, image1)


def test_a_run_that_stops_leaves_the_earlier_outputs_whole(build, tmp_path):
    """The outputs are one commit: an interrupted run into the folder of an earlier one leaves every file of that
    run as it was (issue 34's cut ``pairs.jsonl``)."""
    out = tmp_path / "run"
    _run(build, out, _CountingSIFT(), ["none"], None)
    files = lambda: {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}  # noqa: E731
    before = files()
    assert {"pairs.jsonl", "report.json", "report.md", "pose_error.png"} <= set(before)
    with pytest.raises(KeyboardInterrupt):
        _run(build, out, _StoppedSIFT(stop_at=3), ["none"], None)
    after = files()
    assert {name: after.get(name) for name in before if name != ".lock"} == {
        name: data for name, data in before.items() if name != ".lock"
    }
    assert set(after) == set(before)


def test_a_second_run_and_another_estimator_match_nothing_again(build, tmp_path):
    matcher = _CountingSIFT()
    first, first_lines = _run(build, tmp_path / "a", matcher, ["none", "gt"], MatchCache(tmp_path / "cache"))
    pairs = first["pairs"]
    assert pairs == 4 and matcher.calls >= 2 * pairs and first["cache"]["misses"] == 2 * pairs
    assert not any(line["cached"] for line in first_lines)

    matcher.calls = 0
    second, second_lines = _run(build, tmp_path / "b", matcher, ["none", "gt"], MatchCache(tmp_path / "cache"))
    # Every pose read back too (in the first run, a pair whose modes gave the same matches shared its entry).
    poses = {**first["cache"]["poses"], "hits": 2 * pairs, "misses": 0}
    assert first["cache"]["poses"]["hits"] + first["cache"]["poses"]["misses"] == 2 * pairs
    assert matcher.calls == 0 and second["cache"] == {**first["cache"], "hits": 2 * pairs, "misses": 0, "poses": poses}
    assert second["modes"] == first["modes"] and _figures(second_lines) == _figures(first_lines)
    assert all(line["cached"] for line in second_lines)

    # Another estimator and a sweep: new poses from the same matches.
    third, _ = _run(
        build,
        tmp_path / "c",
        matcher,
        ["none", "gt"],
        MatchCache(tmp_path / "cache"),
        estimators=("poselib", "ransac"),
        threshold_sweep=(0.5, 2.0),
    )
    # Poses made again (a pair's modes with the same matches share theirs within the run, as in the first).
    assert (
        matcher.calls == 0
        and third["cache"]["hits"] == 2 * pairs
        and third["cache"]["poses"] == first["cache"]["poses"]
    )
    assert third["poses"]["gt"]["ransac"]["thresholds"]["1"] == first["poses"]["gt"]["ransac"]["thresholds"]["1"]
    assert list(third["poses"]["gt"]) == ["poselib", "ransac"]
    assert list(third["poses"]["gt"]["poselib"]["thresholds"]) == ["0.5", "1", "2"]
    assert third["modes"]["gt"]["num_matches"] == first["modes"]["gt"]["num_matches"]


def test_adding_a_mode_matches_that_mode_only(build, tmp_path):
    matcher = _CountingSIFT()
    _run(build, tmp_path / "a", matcher, ["none"], MatchCache(tmp_path / "cache"))
    plain_calls, matcher.calls = matcher.calls, 0
    report, lines = _run(build, tmp_path / "b", matcher, ["none", "gt"], MatchCache(tmp_path / "cache"))
    assert plain_calls == 4 and report["cache"]["hits"] == 4 and report["cache"]["misses"] == 4
    assert 4 <= matcher.calls <= 8  # gt only: one guided call a pair, a second on a few-matches fallback
    assert [line["cached"] for line in lines] == [True, False] * 4
    # Other matcher settings are other matches.
    other = _CountingSIFT(max_keypoints=256)
    report, _ = _run(build, tmp_path / "c", other, ["none"], MatchCache(tmp_path / "cache"))
    assert other.calls == 4 and report["cache"]["misses"] == 4


class _LeftHalves:
    """A stand-in network whose boxes are the left half of each image."""

    def predict(self, image0, image1, color="rgb", threads=None):
        return {f"box{k}": np.array([0.0, 0, im.shape[1] / 2, im.shape[0]]) for k, im in enumerate((image0, image1))}


def test_a_checked_mode_starts_from_the_plain_result_of_the_none_mode(build, tmp_path):
    matcher = _CountingSIFT()
    settings = EvaluationSettings(long_side=256, check=GuidanceCheck(plain_enough=0))
    pair_input = open_shards(build, "val")
    run_evaluation(pair_input, matcher, ["none", "model"], tmp_path, settings, model=_LeftHalves(), progress=False)
    lines = [json.loads(line) for line in (tmp_path / "pairs.jsonl").read_text().splitlines()]
    assert matcher.calls == 8  # 4 pairs: plain once (none), the halves once (model); plain is not matched again
    for plain, checked in zip(lines[::2], lines[1::2], strict=True):
        assert checked["path"] in ("guided", "fallback-plain-verified-better") and "grid cells" in checked["reason"]
        assert set(checked["verified"]) == {"plain", "guided"} and checked["seconds"] > plain["seconds"]
        if checked["path"] == "fallback-plain-verified-better":  # the none mode's result itself
            assert checked["num_matches"] == plain["num_matches"] and checked["windows"] == plain["windows"]


def test_overwrite_matches_again_and_a_broken_entry_is_recomputed(build, tmp_path):
    matcher = _CountingSIFT()
    _, first_lines = _run(build, tmp_path / "a", matcher, ["none"], MatchCache(tmp_path / "cache"))
    matcher.calls = 0
    again, lines = _run(build, tmp_path / "b", matcher, ["none"], MatchCache(tmp_path / "cache", overwrite=True))
    assert matcher.calls == 4 and again["cache"]["misses"] == 4 and not any(line["cached"] for line in lines)
    strip = [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(lines)]
    assert strip == [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(first_lines)]
    entries = sorted((tmp_path / "cache" / "none").glob("*.npz"))
    assert len(entries) == 4
    entries[0].write_bytes(b"truncated")
    matcher.calls = 0
    report, _ = _run(build, tmp_path / "c", matcher, ["none"], MatchCache(tmp_path / "cache"))
    assert matcher.calls == 1 and report["cache"] == {**report["cache"], "hits": 3, "misses": 1}


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _forge(path, **arrays):
    """Rewrite the entry with some arrays replaced: a valid zip (its CRCs right), other contents."""
    with np.load(path) as data:
        entry = {k: data[k] for k in data.files}
    np.savez(path, **{**entry, **arrays})


CORRUPTIONS = {
    "flipped byte": _flip_a_byte,
    "truncated": lambda path: path.write_bytes(path.read_bytes()[: path.stat().st_size // 2]),
    "empty": lambda path: path.write_bytes(b""),
    "indices out of range": lambda path: _forge(path, matches=np.array([[0, 10**6]], np.int64), scores=np.ones(1)),
    "NaN keypoints": lambda path: _forge(path, kpts0=np.full((3, 2), np.nan)),
    "wrong dtype": lambda path: _forge(path, kpts1=np.array([["a", "b"]])),
}


@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_an_unusable_cache_entry_is_counted_matched_again_and_rewritten(build, tmp_path, corruption, caplog):
    matcher = _CountingSIFT()
    _, first_lines = _run(build, tmp_path / "a", matcher, ["none"], MatchCache(tmp_path / "cache"))
    entry = sorted((tmp_path / "cache" / "none").glob("*.npz"))[0]
    CORRUPTIONS[corruption](entry)
    matcher.calls = 0
    report, lines = _run(build, tmp_path / "b", matcher, ["none"], MatchCache(tmp_path / "cache"))
    assert matcher.calls == 1, corruption
    assert {k: report["cache"][k] for k in ("hits", "misses", "invalid")} == {"hits": 3, "misses": 1, "invalid": 1}
    assert f"{entry}: unusable cache entry" in caplog.text
    strip = [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(lines)]
    assert strip == [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(first_lines)]
    report, _ = _run(build, tmp_path / "c", matcher, ["none"], MatchCache(tmp_path / "cache"))  # rewritten
    assert matcher.calls == 1 and report["cache"]["hits"] == 4 and report["cache"]["invalid"] == 0


@pytest.mark.parametrize("disk", ["read-only", "full"])
def test_a_cache_that_cannot_be_written_is_logged_once_and_counted(build, tmp_path, disk, caplog, monkeypatch):
    plain, plain_lines = _run(build, tmp_path / "plain", _CountingSIFT(), ["none"], None)
    cache = tmp_path / "cache"
    if disk == "read-only":
        read_only(monkeypatch, cache)
    else:
        full_disk(monkeypatch, limit=100, folder=cache)  # the cache's disk: the report is written elsewhere
    report, lines = _run(build, tmp_path / "a", _CountingSIFT(), ["none"], MatchCache(cache))
    assert report["cache"]["unwritten"] == report["cache"]["misses"] == 4
    assert report["cache"]["poses"]["unwritten"] == report["cache"]["poses"]["misses"] > 0
    assert report["poses"] == plain["poses"]
    untimed = [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(lines)]
    assert untimed == [{k: v for k, v in line.items() if k != "seconds"} for line in _figures(plain_lines)]
    warnings = [r.getMessage() for r in caplog.records if "cache entries are not written" in r.getMessage()]
    reason = "Read-only file system (EROFS)" if disk == "read-only" else "No space left on device (ENOSPC)"
    assert len(warnings) == 1 and warnings[0].startswith(f"{cache}/none") and reason in warnings[0]
    assert not cache.exists() or not [p for p in cache.rglob("*") if p.is_file()], "a partial entry was left"


def test_a_cache_needs_a_matcher_that_records_its_settings(build, tmp_path):
    with pytest.raises(ValueError, match="match cache needs a matcher that records its settings"):
        _run(build, tmp_path / "a", _GridMatcher(), ["none"], MatchCache(tmp_path / "cache"))


def test_cli_writes_the_cache_and_the_sweep(build, tmp_path, capsys):
    args = ["evaluate", "--shards", str(build), "--overlap", "none", "--long-side", "256", "--match-pictures", "0"]
    args += ["--estimator", "ransac,poselib", "--sweep", "0.5,2", "--cache", str(tmp_path / "shared"), "-q"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert report["cache"]["misses"] == 4 and len(list((tmp_path / "shared" / "none").glob("*.npz"))) == 4
    assert report["settings"]["estimators"] == ["ransac", "poselib"] and report["settings"]["threshold_sweep"] == [
        0.5,
        2,
    ]
    assert "| none | poselib |" in capsys.readouterr().out
    assert main([*args, "--out", str(tmp_path / "b"), "--overwrite"]) == 0
    assert json.loads((tmp_path / "b" / "report.json").read_text())["cache"]["misses"] == 4


def test_the_sweep_reports_each_estimators_best_threshold():
    errors = {
        # threshold 2 puts every pair under 5 degrees; 1 and 3 fail one pair each.
        "ransac": {1.0: [1.0, 2.0, np.inf], 2.0: [1.0, 2.0, 3.0], 3.0: [np.inf, 2.0, 3.0]},
        "poselib": {1.0: [1.0, 1.0, 1.0], 2.0: [1.0, 1.0, 1.0]},  # equal: the smaller threshold
    }
    summary = sweep_summary(errors)
    assert summary["ransac"]["best_threshold"] == 2.0 and summary["poselib"]["best_threshold"] == 1.0
    best = summary["ransac"]
    assert [best["auc@5"], best["auc@10"], best["auc@20"]] == pose_auc([1.0, 2.0, 3.0])
    assert best["thresholds"]["1"] == pose_auc([1.0, 2.0, np.inf]) and list(best["thresholds"]) == ["1", "2", "3"]


@pytest.mark.parametrize(
    ("modes", "kwargs", "message"),
    [
        ([], {}, "overlap modes must be distinct ones of none, gt, model, matches, got []"),
        (["none", "none"], {}, "must be distinct"),
        (["none", "boxes"], {}, "got ['none', 'boxes']"),
        (["gt"], {"pair_input": PairInput("pairs.txt", [], 0, has_boxes=False)}, "pairs of pairs.txt do not have"),
        (["model"], {"pair_input": PairInput("shards", [], 0, has_boxes=True)}, "--overlap model needs a model"),
    ],
)
def test_overlap_modes_are_checked_in_one_place(modes, kwargs, message):
    with pytest.raises(ValueError) as info:
        check_modes(modes, **kwargs)
    assert message in str(info.value)


def test_run_evaluation_and_the_cli_use_that_check(build, records, synthetic_root, tmp_path, capsys):
    with pytest.raises(ValueError, match="must be distinct"):
        run_evaluation(open_shards(build, "val"), _GridMatcher(), ["gt", "gt"], tmp_path / "out", progress=False)
    assert check_modes(OVERLAP_MODES) == list(OVERLAP_MODES)
    with pytest.raises(SystemExit):  # argparse: an unknown mode is a usage error
        main(["evaluate", "--shards", str(build), "--overlap", "none,boxes", "--out", str(tmp_path / "out")])
    assert "expected overlap modes of none, gt, model, matches" in capsys.readouterr().err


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

    from oetr.geometry.visibility import depth_overlap

    root = shared_data / "megadepth_sample"
    info = np.load(root / "sample.npz", allow_pickle=True)  # pickled scene_info: trusted shared data
    i, j = 1474, 1462  # the two shipped images (../shared/data/README.md)
    K0, K1 = info["intrinsics"][i], info["intrinsics"][j]
    T_0to1 = info["poses"][j] @ np.linalg.inv(info["poses"][i])
    depths = [h5py.File(root / info["depth_paths"][k], "r")["depth"][()] for k in (i, j)]  # image-sized
    cameras = (Camera(K, depth.shape[1], depth.shape[0]) for K, depth in zip((K0, K1), depths, strict=True))
    *_, box0, box1 = depth_overlap(*depths, PairGeometry(*cameras, Pose(T_0to1)), rel_tol=0.02, stride=2)
    line = [info["image_paths"][i], info["image_paths"][j], *(_numbers(m) for m in (K0, K1, T_0to1, box0, box1))]
    (tmp_path / "pairs.txt").write_text(" ".join(line) + "\n")
    out = tmp_path / "megadepth"
    args = ["evaluate", "--pairs", str(tmp_path / "pairs.txt"), "--images", str(root), "--overlap", "none,gt"]
    assert main([*args, "--out", str(out), "-q"]) == 0
    report = json.loads((out / "report.json").read_text())
    none, gt = report["modes"]["none"], report["modes"]["gt"]
    # Observed (SIFT, 640 px, scale ratio 3.0): matches 283 -> 1148, precision 92.6 -> 99.7 %, matching score
    # 8.0 -> 35.3 %, AUC@20 52.2 -> 96.1 (OpenCV's RANSAC on plain matching's one pair varies with the matches: with
    # OpenCV's default SIFT threshold it was 95.6, PoseLib gives 98.7 now).
    assert gt["strata"]["[2,3)"]["pairs"] == 1 and gt["paths"] == {"guided": 1}
    assert gt["num_matches"] > 2 * none["num_matches"] and gt["precision"] > none["precision"] + 0.05
    assert gt["matching_score"] > 2 * none["matching_score"]
    assert gt["auc@20"] > 0.8 and gt["auc@10"] >= none["auc@10"]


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
