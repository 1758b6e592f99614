"""``oetr box-report``, the box report as a subcommand of ``oetr``: a bad checkpoint is one line, exit status 2;
the report's drawing of pairs with their boxes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.build.run import BuildSettings, run_build
from oetr.cli.main import main
from oetr.eval.box_report import draw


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
