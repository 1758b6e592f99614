"""``oetr box-report``, the box report as a subcommand of ``oetr``: a bad checkpoint, a size out of its bounds,
shards without a usable pair and non-finite boxes are one line, exit status 2; the report is strict JSON; the
report's drawing of pairs with their boxes."""

from __future__ import annotations

import json
import tarfile

import cv2
import numpy as np
import pytest

from datagen.build.run import BuildSettings, run_build
from oetr.cli.main import main
from oetr.eval.box_report import draw
from oetr.model import OETR


@pytest.fixture(scope="module")
def shards(synthetic_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("box_report_shards")
    run_build(BuildSettings(source="synthetic", root=str(synthetic_root), pairs_per_scene=6), out, progress=False)
    return out


def test_box_report_missing_checkpoint_is_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.ckpt"
    code = main(["box-report", "--checkpoint", str(missing), "--shards", str(tmp_path), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and str(missing) in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()


def test_the_drawing_shows_the_pairs_asked_for_with_both_boxes(shards, tmp_path):
    """One row of 240 px per pair asked for (none asked for: no file), the ground truth in green and the
    prediction in red on each image."""
    manifest = json.loads((shards / "manifest.json").read_text())
    urls = [str(shards / s) for s in manifest["splits"]["val"]["shards"]]
    record = json.loads((shards / "pairs.jsonl").read_text().splitlines()[-1])
    assert record["split"] == "val"
    row = {"key": record["key"]}
    for k in "01":  # the top-left quarter of each image as ground truth, the bottom-right one as prediction
        w, h = record[f"size{k}"]
        row[f"gt{k}"], row[f"pred{k}"] = [0.0, 0.0, w / 2, h / 2], [w / 2, h / 2, w, h]
    assert draw([], urls, 8, tmp_path / "none.png") is None and not (tmp_path / "none.png").exists()
    assert draw([row], urls, 0, tmp_path / "zero.png") is None and not (tmp_path / "zero.png").exists()
    sheet = cv2.imread(str(draw([row], urls, 1, tmp_path / "one.png")))
    assert sheet.shape[0] == 240 + 4
    green = (sheet[..., 1] == 200) & (sheet[..., 0] == 0) & (sheet[..., 2] == 0)
    red = (sheet[..., 2] == 255) & (sheet[..., 0] == 0) & (sheet[..., 1] == 0)
    w0, h0 = record["size0"]
    left = round(w0 * 240 / h0)  # the first image's width in the drawing
    for mask in (green, red):  # on both images of the pair
        assert mask[:, :left].any() and mask[:, left:].any()
    rows, cols = np.nonzero(green[:, :left])
    assert rows.max() <= 122 and cols.max() <= left // 2 + 2  # the top-left quarter's box
    rows, cols = np.nonzero(red[:, :left])
    assert rows.min() >= 118 and cols.min() >= left // 2 - 2


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--max-pairs", "-3"], "--max-pairs must be at least 1, got -3"),
        (["--max-pairs", "0"], "--max-pairs must be at least 1, got 0"),
        (["--long-side", "0"], "--long-side must be in 32..8192 px, got 0"),
        (["--long-side", "8193"], "--long-side must be in 32..8192 px, got 8193"),
        (["--pictures", "-1"], "--pictures must be in 0..64, got -1"),
        (["--pictures", "65"], "--pictures must be in 0..64, got 65"),
    ],
)
def test_sizes_out_of_bounds_are_refused_before_anything_is_loaded(tmp_path, capsys, flags, message):
    """The checkpoint does not exist: the flag is refused first."""
    args = ["--checkpoint", str(tmp_path / "missing.ckpt"), "--shards", str(tmp_path), "--out", str(tmp_path / "r")]
    assert main(["box-report", *args, *flags]) == 2
    assert capsys.readouterr().err == f"error: {message}\n"
    assert not (tmp_path / "r").exists()


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("box_report_checkpoint") / "small.ckpt"
    OETR("small").save_checkpoint(path)
    return path


def last_line(capsys) -> str:
    """The last line of stderr: the error, after the progress bar's."""
    return capsys.readouterr().err.splitlines()[-1]


def test_shards_without_a_usable_pair_are_one_line_and_no_report(tmp_path, checkpoint, capsys):
    """An empty shard has no pair to report on: no report of NaNs (which is no JSON), one line naming it."""
    empty = tmp_path / "empty-000000.tar"
    tarfile.open(empty, "w").close()
    args = ["box-report", "--checkpoint", str(checkpoint), "--shards", str(empty), "--out", str(tmp_path / "r")]
    assert main(args) == 2
    error = last_line(capsys)
    assert error.startswith(f"error: {empty}: not one usable pair to report on (skipped: none)"), error
    assert not (tmp_path / "r").exists()


def strict_json(text: str):
    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_the_report_is_strict_json_and_non_finite_boxes_are_refused(shards, tmp_path, checkpoint, capsys):
    out = tmp_path / "r"
    args = ["box-report", "--checkpoint", str(checkpoint), "--shards", str(shards), "--out", str(out)]
    assert main([*args, "--max-pairs", "2", "--pictures", "0"]) == 0
    report = strict_json((out / "report.json").read_text())
    assert report["overall"]["pairs"] == 2
    assert len([strict_json(line) for line in (out / "pairs.jsonl").read_text().splitlines()]) == 2
    capsys.readouterr()

    def diverged(self, image0, image1, **kwargs):
        return {"box0": np.array([0.0, 0.0, np.nan, 1.0]), "box1": np.array([0.0, 0.0, 1.0, 1.0])}

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(OETR, "predict", diverged)
        assert main([*args[:-1], str(tmp_path / "nan")]) == 2
    error = last_line(capsys)
    assert error.startswith(f"error: {checkpoint}: the network gave non-finite boxes for pair "), error
    assert not (tmp_path / "nan").exists()


def test_a_report_that_fails_keeps_the_earlier_one_whole(shards, tmp_path, checkpoint, monkeypatch, capsys):
    """The four files are one commit: a picture that cannot be written leaves the earlier report as it was."""
    out = tmp_path / "r"
    args = ["box-report", "--checkpoint", str(checkpoint), "--shards", str(shards), "--out", str(out)]
    assert main([*args, "--max-pairs", "2", "--pictures", "1"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".lock"}
    assert set(before) == {"report.json", "pairs.jsonl", "report.md", "pairs.png"}
    monkeypatch.setattr("oetr.eval.box_report.cv2.imwrite", lambda path, image: False)
    assert main([*args, "--max-pairs", "3", "--pictures", "1"]) == 2
    assert last_line(capsys) == f"error: {out}/pairs.png: cannot write the picture (EIO); nothing in {out} was changed"
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".lock"} == before
