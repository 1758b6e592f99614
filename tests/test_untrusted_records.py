"""Shard records are untrusted input: every reader checks them, counts what it skips, and never crashes,
spins or writes outside its output folder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import webdataset as wds

from datagen.build.run import BuildSettings, run_build
from datagen.errors import BadInputError
from datagen.report.show import show
from datagen.report.stats import read_records
from oetr.cli.main import main as oetr_main
from oetr.data.record_checks import check_record
from oetr.data.records import PairRecord
from oetr.data.shard_samples import ShardReadError, SkipLog, decoded_samples
from oetr.eval.ground_truth_files import parse_pairs_file
from oetr.eval.inputs import BAD_SAMPLE, InputError, Skipped, open_shards
from oetr.utils.drawing import draw_box
from training.cli import main as train_main
from training.data import ShardPairs
from training.processing import PairProcessor


@pytest.fixture(scope="module")
def build(synthetic_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("untrusted")
    run_build(BuildSettings(source="synthetic", root=str(synthetic_root), pairs_per_scene=6), out, progress=False)
    return out


@pytest.fixture(scope="module")
def samples(build) -> list[dict]:
    """The raw samples of the build's val split (field name -> bytes)."""
    manifest = json.loads((build / "manifest.json").read_text())
    urls = [str(build / s) for s in manifest["splits"]["val"]["shards"]]
    raw = wds.WebDataset(urls, shardshuffle=False)
    return [{k: v for k, v in s.items() if k == "__key__" or not k.startswith("__")} for s in raw]


def _meta(sample: dict) -> dict:
    return json.loads(sample["meta.json"])


def _with_meta(sample: dict, meta: dict | bytes) -> dict:
    data = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    return {**sample, "meta.json": data}


def _write_shard(path: Path, samples: list[dict]) -> Path:
    with wds.TarWriter(str(path), encoder=False) as writer:
        for n, sample in enumerate(samples):
            writer.write({**sample, "__key__": f"s{n:04d}"})  # tar names need not be the record's key
    return path


def _mutated(meta: dict, field: str, value) -> dict:
    out = json.loads(json.dumps(meta))
    parts = field.split(".")
    target = out
    for part in parts[:-1]:
        target = target[int(part)] if isinstance(target, list) else target[part]
    last = parts[-1]
    if isinstance(target, list):
        target[int(last)] = value
    else:
        target[last] = value
    return out


REFLECTION = [[-1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
BAD_FIELDS = [
    ("key", "/tmp/x", "key"),
    ("key", "../../escape", "key"),
    ("key", "a.b", "key"),
    ("box0", [0, 0, math.nan, 10], "box0"),
    ("box1", [0, 0, 1e308, 10], "box1"),
    ("box0.2", "12", "box0"),
    ("K0", [[1, 0], [0, 1]], "K0"),
    ("K1.0.0", math.inf, "K1"),
    ("K0.0.0", -500.0, "K0"),
    ("T_0to1", [[0.0] * 4] * 4, "T_0to1"),
    ("T_0to1", REFLECTION, "T_0to1"),
    ("T_0to1.0.3", math.nan, "T_0to1"),
    ("size0", ["640", 480], "size0"),
    ("size1", [640], "size1"),
    ("size0", [True, 480], "size0"),
    ("overlap", 1.5, "overlap"),
    ("scale_ratio", 0.2, "scale_ratio"),
    ("depth_unit0", -1.0, "depth_unit0"),
    ("depth_size1", [0, 10], "depth_size1"),
    ("gt", "guess", "gt"),
]


@pytest.mark.parametrize(("field", "value", "named"), BAD_FIELDS)
def test_each_malformed_field_is_refused_by_name(samples, field, value, named):
    meta = _meta(samples[0])
    check_record(meta)  # the original passes
    with pytest.raises(ValueError, match=named):
        check_record(_mutated(meta, field, value))
    with pytest.raises(ValueError, match=named):
        PairRecord.from_json(json.dumps(_mutated(meta, field, value)))


def test_deeply_nested_json_is_a_bad_record_not_a_recursion_error():
    with pytest.raises(ValueError, match="nested too deeply"):
        PairRecord.from_json(b"[" * 200_000 + b"]" * 200_000)


def _hostile_samples(samples: list[dict]) -> list[dict]:
    meta = _meta(samples[0])
    return [
        _with_meta(samples[0], _mutated(meta, "key", "/tmp/oetr-escape")),
        _with_meta(samples[0], _mutated(meta, "box0", [0, 0, math.nan, 10])),
        _with_meta(samples[0], _mutated(meta, "box1", [0, 0, 1e308, 1e308])),
        _with_meta(samples[0], _mutated(meta, "K0.0.0", math.inf)),
        _with_meta(samples[0], _mutated(meta, "T_0to1", REFLECTION)),
        _with_meta(samples[0], b"[" * 100_000),
        {**samples[0], "image1.jpg": b"not a jpeg"},
    ]


def test_evaluate_skips_hostile_records_and_writes_only_inside_out(samples, tmp_path, capsys):
    """A key that is an absolute path, NaN and huge boxes, a non-finite K, a reflection, a nested meta.json:
    counted skips; the good samples that follow in the same shard are evaluated; nothing escapes --out."""
    shard = _write_shard(tmp_path / "hostile.tar", [*_hostile_samples(samples), *samples[:2]])
    pairs = list(open_shards(shard).pairs)
    skipped = [p for p in pairs if isinstance(p, Skipped)]
    assert len(skipped) == 7 and {p.reason for p in skipped} == {BAD_SAMPLE}
    assert [p.key for p in pairs if not isinstance(p, Skipped)] == [_meta(s)["key"] for s in samples[:2]]
    out = tmp_path / "out"
    args = ["evaluate", "--shards", str(shard), "--overlap", "none", "--match-pictures", "9", "--out", str(out), "-q"]
    assert oetr_main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["pairs"] == 2 and report["skipped"]["count"] == 7
    assert not list(Path("/tmp").glob("oetr-escape*"))
    assert all(p.resolve().is_relative_to(out.resolve()) for p in out.rglob("*"))


def test_training_skips_and_counts_hostile_records(samples, tmp_path):
    """String and ragged fields, a zero T, non-finite values, deep JSON: counted skips, never a crash."""
    meta = _meta(samples[0])
    extra = [
        _with_meta(samples[0], _mutated(meta, "size0", ["640", "480"])),
        _with_meta(samples[0], _mutated(meta, "K1", [[1, 0, 0], [0, 1], [0, 0, 1]])),
        _with_meta(samples[0], _mutated(meta, "T_0to1", [[0.0] * 4] * 4)),
        _with_meta(samples[0], _mutated(meta, "depth_unit1", "mm")),
    ]
    hostile = [*_hostile_samples(samples), *extra]
    shard = _write_shard(tmp_path / "hostile.tar", [*hostile, samples[1]])
    dataset = ShardPairs([str(shard)], PairProcessor(64, 64), 1, 0, 0, 1, train=False, total_samples=1)
    (batch,) = list(dataset)
    assert batch["key"] == [_meta(samples[1])["key"]] and int(batch["skipped"]) == len(hostile)


def test_training_stops_with_one_error_when_no_shard_is_usable(samples, tmp_path):
    """Every training shard unreadable (garbage) or every record bad: the resampling stream stops with a
    ShardReadError after a bounded number of failures instead of spinning forever."""
    garbage = tmp_path / "garbage.tar"
    garbage.write_bytes(b"\x00not a tar" * 100)
    bad = _write_shard(tmp_path / "bad.tar", [_with_meta(s, b"{") for s in samples])
    for urls in ([str(garbage)], [str(bad)], [str(garbage), str(bad)]):
        dataset = ShardPairs(urls, PairProcessor(64, 64), batch_size=2, seed=0, rank=0, world_size=1, train=True)
        with pytest.raises(ShardReadError, match="not one usable sample"):
            next(iter(dataset))


@pytest.mark.parametrize("workers", [0, 1])
def test_oetr_train_on_unusable_shards_is_one_error_line(samples, tmp_path, capsys, workers):
    """Also when the error comes from a loader worker process (re-raised with its traceback text)."""
    garbage = tmp_path / "garbage.tar"
    garbage.write_bytes(b"\x00not a tar" * 100)
    args = [
        "fit", "-c", str(Path(__file__).resolve().parents[1] / "training" / "configs" / "tiny-cpu.yaml"),
        f"--data.shards={garbage}", f"--data.val_shards={garbage}", f"--data.num_workers={workers}",
        "--data.batch_size=2", "--data.resize=64", "--data.pad_to=64", "--data.epoch_samples=4",
        f"--trainer.default_root_dir={tmp_path / 'run'}", "--trainer.logger=false", "--trainer.max_epochs=1",
        "--trainer.enable_progress_bar=false", "--model.panel_every_n_steps=0",
    ]  # fmt: skip
    assert train_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: ") and "not one usable sample" in err and "Traceback" not in err, err


def test_a_truncated_validation_shard_yields_what_precedes_the_break(samples, tmp_path):
    full = _write_shard(tmp_path / "full.tar", samples)
    data = full.read_bytes()
    truncated = tmp_path / "truncated.tar"
    truncated.write_bytes(data[: len(data) * 2 // 3])
    skips = SkipLog("test")
    decoded = list(decoded_samples([str(truncated)], skips, depth=False))
    assert 0 < len(decoded) < len(samples) and skips.counts == {"unreadable-shard": 1}
    dataset = ShardPairs([str(truncated)], PairProcessor(64, 64), 4, 0, 0, 1, train=False, total_samples=len(samples))
    batches = list(dataset)
    assert sum(int(b["valid"].sum()) for b in batches) == len(decoded)


def test_show_and_stats_on_bad_input_end_in_one_error_or_a_counted_skip(build, samples, tmp_path, caplog):
    # show: a bad image and a truncated shard are skipped; the rest is drawn.
    folder = tmp_path / "build"
    folder.mkdir()
    shard = _write_shard(folder / "val.tar", [{**samples[0], "image0.jpg": b"garbage"}, *samples[1:]])
    broken = folder / "broken.tar"
    broken.write_bytes(shard.read_bytes()[:1500])
    manifest = {"splits": {"val": {"shards": ["val.tar", "broken.tar"], "pairs": len(samples) + 1}}}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert show(folder, n=3)[0].is_file()
    # show: garbage manifests are one error.
    bad_manifests = [{"splits": {"val": {"shards": "val.tar"}}}, {"splits": {"val": {"shards": ["/etc/passwd"]}}}]
    for text in ("{", *map(json.dumps, bad_manifests)):
        (folder / "manifest.json").write_text(text)
        with pytest.raises(BadInputError, match="manifest"):
            show(folder, n=1)
    # stats: garbage lines are counted and skipped; a file of nothing but garbage is one error.
    lines = (build / "pairs.jsonl").read_text().splitlines()
    (folder / "pairs.jsonl").write_text("\n".join([lines[0], "{not json", json.dumps({"key": 3}), "[" * 50_000]) + "\n")
    assert len(read_records(folder)) == 1
    (folder / "pairs.jsonl").write_text("garbage\n")
    with pytest.raises(BadInputError, match="no valid pair record"):
        read_records(folder)


def test_ground_truth_files_refuse_a_reflection(tmp_path):
    K = "500 0 320 0 510 240 0 0 1"
    mirror = "-1 0 0 0.5 0 1 0 0 0 0 1 0.1 0 0 0 1"
    path = tmp_path / "pairs.txt"
    path.write_text(f"a.jpg b.jpg 0 0 {K} {K} {mirror}\n")
    with pytest.raises(InputError, match=r"pairs\.txt:1: T_0to1 is not a rigid transform"):
        parse_pairs_file(path)


def test_a_huge_box_is_drawn_clamped():
    canvas = np.zeros((20, 30, 3), np.uint8)
    draw_box(canvas, [1e308, -1e308, math.inf, math.nan], (255, 0, 0))  # no OverflowError, nothing on the canvas
    draw_box(canvas, [2, 2, 10, 10], (0, 255, 0), scale=1e300)
    assert not canvas.any()
    draw_box(canvas, [0, 0, 1e308, 1e308], (0, 0, 255))  # its top-left edges show
    assert canvas[0, :, 2].all() and canvas[:, 0, 2].all()
