"""Box-accuracy report of a trained checkpoint on held-out shards, against the trivial baseline.

    oetr box-report --checkpoint runs/tiny-cpu/.../last.ckpt --shards demo/shards --out demo/report

For every pair of the split, the checkpoint's boxes come from the public inference path
(:meth:`oetr.model.OETR.predict` on the images as stored in the shards) and are compared with the
ground truth (:func:`oetr.geometry.boxes.box_metrics`: mean IoU, recall at IoU 0.5/0.75/0.9, overall IoU),
overall and per scale-ratio stratum, beside two baselines: the whole image, and the tight boxes of
the RANSAC inliers of a low-resolution SIFT pass (:mod:`oetr.guidance.first_pass`, what users try first).
``--reference`` adds a second network (e.g. the shipped model beside a freshly trained one). Writes
``report.json``, ``pairs.jsonl``, ``report.md`` and ``pairs.png`` (ground truth green, prediction red, the
reference blue) into ``--out``, as one commit (:mod:`oetr.utils.output_set`), and prints the table. The command
is :mod:`oetr.cli.box_report`.
"""

from __future__ import annotations

import errno
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from oetr.data.shard_samples import (
    BadSampleError,
    BrokenShard,
    ShardReadError,
    SkipLog,
    decode_sample,
    decoded_samples,
    raw_samples,
)
from oetr.geometry.boxes import SCALE_STRATUM_NAMES, box_metrics, scale_stratum
from oetr.guidance.first_pass import MatchesOverlap
from oetr.model import OETR
from oetr.utils.drawing import draw_box, fit_height
from oetr.utils.files import write_text_atomically
from oetr.utils.output_set import OutputSet
from oetr.utils.signals import raise_if_interrupted

PICTURE = "pairs.png"


def predict_split(
    model: OETR,
    urls: list[str],
    long_side: int | None,
    max_pairs: int | None,
    reference: OETR | None = None,
    first_pass: MatchesOverlap | None = None,
    names: tuple[str, str] = ("the network", "the reference network"),
) -> tuple[list[dict], dict[str, int]]:
    """Per pair: key, scale ratio, image sizes, ground-truth, predicted (``pred``), reference network
    (``ref``) and first-pass (``matches``) boxes, stored-image pixels; and the samples skipped
    (undecodable images, bad records), counted by reason.

    Raises:
        ValueError: a network that gives non-finite boxes, named by ``names`` (the model's, the reference's),
            naming the pair: a NaN box has no IoU, and JSON holds no NaN.
    """
    rows, skips = [], SkipLog("the shards of the report")
    first_pass = first_pass or MatchesOverlap()
    for decoded in tqdm(decoded_samples(urls, skips, depth=False), desc="predict", unit="pair"):
        raise_if_interrupted()
        record, (image0, image1) = decoded.record, decoded.images
        boxes = finite(model.predict(image0, image1, color="rgb", long_side=long_side), names[0], record.key)
        matches = first_pass(image0, image1)
        row = {
            "key": record.key,
            "scale_ratio": record.scale_ratio,
            "size0": list(record.size0),
            "size1": list(record.size1),
            "gt0": list(record.box0),
            "gt1": list(record.box1),
            "pred0": boxes["box0"].tolist(),
            "pred1": boxes["box1"].tolist(),
            "matches0": matches[0].tolist(),
            "matches1": matches[1].tolist(),
        }
        if reference is not None:
            ref = finite(reference.predict(image0, image1, color="rgb"), names[1], record.key)
            row.update(ref0=ref["box0"].tolist(), ref1=ref["box1"].tolist())
        rows.append(row)
        if max_pairs and len(rows) >= max_pairs:
            break
    return rows, dict(skips.counts)


def finite(boxes: dict[str, np.ndarray], network: str, key: str) -> dict[str, np.ndarray]:
    """``boxes`` of the ``predict`` of ``network`` (its checkpoint), when they are finite: finite weights can
    still overflow (a checkpoint trained to divergence)."""
    if not all(np.isfinite(boxes[k]).all() for k in ("box0", "box1")):
        raise ValueError(f"{network}: the network gave non-finite boxes for pair {key}")
    return boxes


def summarize(rows: list[dict]) -> dict:
    """Metrics of the model and of the whole-image baseline, overall and per stratum."""

    def metrics(subset: list[dict]) -> dict:
        gt = [r[f"gt{k}"] for r in subset for k in "01"]
        out = {"pairs": len(subset), "model": box_metrics([r[f"pred{k}"] for r in subset for k in "01"], gt)}
        if subset and "ref0" in subset[0]:
            out["reference"] = box_metrics([r[f"ref{k}"] for r in subset for k in "01"], gt)
        out["matches"] = box_metrics([r[f"matches{k}"] for r in subset for k in "01"], gt)
        out["whole_image"] = box_metrics([[0, 0, *r[f"size{k}"]] for r in subset for k in "01"], gt)
        return out

    strata = {name: [r for r in rows if scale_stratum(r["scale_ratio"]) == name] for name in SCALE_STRATUM_NAMES}
    return {"overall": metrics(rows), "strata": {name: metrics(rs) for name, rs in strata.items() if rs}}


ESTIMATORS = ("model", "reference", "matches", "whole_image")


def markdown(summary: dict, checkpoint: str, reference: str | None = None) -> str:
    names = list(summary["overall"]["model"])
    lines = [
        f"# Overlap boxes of `{checkpoint}`",
        "",
        f"{summary['overall']['pairs']} held-out pairs, both images each. Baselines: the whole image, and "
        f"`matches` (tight boxes of the RANSAC inliers of a {MatchesOverlap.long_side}-px SIFT pass)"
        + (f"; reference: `{reference}`." if reference else "."),
        "",
        "| | pairs | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    groups = [("all", summary["overall"]), *summary["strata"].items()]
    for label, group in groups:
        for who in (w for w in ESTIMATORS if w in group):
            values = " | ".join(f"{group[who][n]:.3f}" for n in names)
            lines.append(f"| {label} {who.replace('_', ' ')} | {group['pairs']} | {values} |")
    return "\n".join(lines) + "\n"


def draw(rows: list[dict], urls: list[str], n: int, path: Path) -> Path | None:
    """The first ``n`` pairs with ground truth (green) and prediction (red); ``None`` (nothing
    written) when there is no pair to draw."""
    wanted = {r["key"]: r for r in rows[: max(n, 0)]}
    if not wanted:
        return None
    tiles = []
    for raw in raw_samples(urls):  # bad samples and broken shards: counted by predict_split, passed over here
        if isinstance(raw, BrokenShard):
            continue
        try:
            sample = decode_sample(raw, depth=False)
        except BadSampleError:
            continue
        row = wanted.get(sample.record.key)
        if row is None:
            continue
        pair = []
        for k, rgb in zip("01", sample.images, strict=True):
            image, s = fit_height(np.ascontiguousarray(rgb[..., ::-1]), 240)
            drawn = [(row[f"gt{k}"], (0, 200, 0)), (row[f"pred{k}"], (0, 0, 255))]
            if f"ref{k}" in row:
                drawn.append((row[f"ref{k}"], (255, 128, 0)))
            for box, colour in drawn:
                draw_box(image, box, colour, s)
            pair += [image, np.zeros((240, 4, 3), np.uint8)]
        tiles.append(np.concatenate(pair, axis=1))
        if len(tiles) == len(wanted):
            break
    if not tiles:
        return None
    width = max(t.shape[1] for t in tiles)
    sheet = np.concatenate([np.pad(t, ((0, 4), (0, width - t.shape[1]), (0, 0))) for t in tiles], axis=0)
    if not cv2.imwrite(str(path), sheet):
        raise OSError(errno.EIO, "cannot write the picture", str(path))
    return path


def shards_name(urls: list[str]) -> str:
    """The shards ``urls`` in a few words: the one shard, or the first and how many more."""
    if not urls:
        return "no shards"
    return urls[0] if len(urls) == 1 else f"{urls[0]} and {len(urls) - 1} more shards"


def write_box_report(
    model: OETR,
    urls: list[str],
    out: Path,
    description: dict,
    long_side: int | None = None,
    max_pairs: int | None = None,
    reference: OETR | None = None,
    reference_name: str | None = None,
    pictures: int = 8,
) -> tuple[dict, str]:
    """Predict the pairs of the shards ``urls`` (:func:`predict_split`) and write into ``out``: ``report.json``
    (``description``: the checkpoint, shards and split it names; then the summary), ``pairs.jsonl``,
    ``report.md`` (``reference_name`` names the ``reference`` network) and ``pairs.png`` (``pictures`` pairs).
    Returns the summary (with the ``skipped`` sample counts) and the markdown table.

    Raises:
        oetr.data.shard_samples.ShardReadError: shards that yield no usable pair (nothing is written).
        ValueError: a network that gives non-finite boxes (:func:`predict_split`).
    """
    names = (description["checkpoint"], reference_name or "the reference network")
    rows, skipped = predict_split(model, urls, long_side, max_pairs, reference, names=names)
    if not rows:  # no metric is defined on no pair: a report of NaNs would say nothing (and is no JSON)
        raise ShardReadError(f"{shards_name(urls)}: not one usable pair to report on (skipped: {skipped or 'none'})")
    summary = summarize(rows)
    report = {**description, "skipped": skipped, **summary}
    table = markdown(summary, description["checkpoint"], reference_name)
    texts = {
        "report.json": json.dumps(report, indent=2, allow_nan=False),
        "pairs.jsonl": "".join(json.dumps(r, allow_nan=False) + "\n" for r in rows),
        "report.md": table,
    }
    with OutputSet(out) as outputs:  # the four files replace an earlier report's together, or not at all
        for name, text in texts.items():
            outputs.write(name, lambda path, text=text: write_text_atomically(path, text))
        drawn = []  # the picture's path, None when there is no pair to draw
        outputs.write(PICTURE, lambda path: drawn.append(draw(rows, urls, pictures, path)))
        outputs.commit([*texts, PICTURE] if drawn[0] is not None else list(texts), remove=[PICTURE])
    return {**summary, "skipped": skipped}, table
