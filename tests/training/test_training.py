"""Lightning training on shards made in the test: loader, labels under crops, DDP, resume, bad samples, bad
checkpoints to resume from, torch threads."""

from __future__ import annotations

import io
import json
import os
import pickle
import random
import subprocess
import sys
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch
import webdataset as wds

from datagen.build.run import BuildSettings, run_build
from datagen.scene import View
from datagen.sources import open_source
from datagen.training_pairs.overlap import dense_overlap
from oetr.data.shard_samples import decode_sample
from oetr.data.shard_specs import resolve_shards
from oetr.geometry.visibility import sample_depth
from oetr.model import OETR
from oetr.model.checkpoint import SHIPPED_WEIGHTS
from training.augment import Augmentation
from training.cli import main as train_main
from training.data import ShardDataModule, ShardPairs
from training.module import InitWeightsError, OETRModule
from training.processing import PairProcessor, collate, crop_labels

CONFIG = Path(__file__).resolve().parents[2] / "training" / "configs" / "tiny-cpu.yaml"


@pytest.fixture(scope="module")
def shards(synthetic_root, tmp_path_factory):
    """Shards from the session's synthetic scenes, depth stored at full resolution (exact crops)."""
    out = tmp_path_factory.mktemp("shards")
    run_build(
        BuildSettings(source="synthetic", root=str(synthetic_root), depth_size=256, pairs_per_scene=0),
        out,
        progress=False,
    )
    return out


def _samples(out: Path, split: str = "train"):
    manifest = json.loads((out / "manifest.json").read_text())
    return list(wds.WebDataset([str(out / s) for s in manifest["splits"][split]["shards"]], shardshuffle=False))


def _fit_args(shards: Path, root: Path, *extra: str) -> list[str]:
    return [
        "fit",
        "-c",
        str(CONFIG),
        f"--data.shards={shards}",
        "--data.num_workers=0",
        "--data.batch_size=2",
        "--data.resize=128",
        "--data.pad_to=128",
        "--data.epoch_samples=8",
        f"--trainer.default_root_dir={root}",
        "--trainer.logger=false",
        "--trainer.enable_progress_bar=false",
        "--trainer.max_epochs=1",
        "--model.panel_every_n_steps=0",
        *extra,
    ]


class _FakeTrainer:
    def __init__(self, rank: int, world: int):
        self.global_rank, self.world_size, self.current_epoch = rank, world, 0


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_yields_exactly_the_configured_batches_per_rank(shards, workers):
    for rank in (0, 1):
        dm = ShardDataModule(str(shards), batch_size=3, resize=96, pad_to=96, epoch_samples=20, num_workers=workers)
        dm.trainer = _FakeTrainer(rank, 2)
        loader = dm.train_dataloader()
        batches = list(loader)
        assert len(batches) == len(loader) == 4  # ceil(20 / (3 * 2)); the length tells Lightning
        assert all(b["image0"].shape == (3, 3, 96, 96) and b["mask0"].dtype == torch.bool for b in batches)


def test_validation_ranks_get_equal_batches_and_cover_every_pair(shards):
    manifest = json.loads((shards / "manifest.json").read_text())
    total = manifest["splits"]["val"]["pairs"]
    keys, counts = [], []
    for rank in (0, 1):
        dm = ShardDataModule(str(shards), batch_size=4, resize=96, pad_to=96, num_workers=0)
        dm.trainer = _FakeTrainer(rank, 2)
        batches = list(dm.val_dataloader())
        counts.append(sum(len(b["key"]) for b in batches))
        keys += [k for b in batches for k, v in zip(b["key"], b["valid"].tolist(), strict=True) if v]
    assert counts[0] == counts[1] == -(-total // 2)
    assert sorted(keys) == sorted(
        json.loads(r)["key"]
        for r in (shards / "pairs.jsonl").read_text().splitlines()
        if json.loads(r)["split"] == "val"
    )


def test_a_rank_without_validation_pairs_pads_with_placeholders(shards):
    """More ranks than validation pairs: the empty rank still runs the common number of batches."""
    total = json.loads((shards / "manifest.json").read_text())["splits"]["val"]["pairs"]
    world = total + 1
    urls = resolve_shards(str(shards), "val").urls
    dataset = ShardPairs(
        urls, PairProcessor(96, 96), 4, seed=0, rank=total, world_size=world, train=False, total_samples=total
    )
    batches = list(dataset)
    assert len(batches) == 1 and batches[0]["valid"].tolist() == [False]
    real = next(iter(ShardPairs(urls, PairProcessor(96, 96), 4, 0, 0, world, train=False, total_samples=total)))
    assert set(batches[0]) == set(real) and all(batches[0][k].shape == real[k].shape for k in ("image0", "K1", "box0"))


def test_boxes_recomputed_after_a_crop_match_datagen_on_the_cropped_images(shards, synthetic_root):
    """crop_labels (from the shard's depth) vs datagen's ground truth on cropped views of the source."""
    scene = open_source("synthetic", synthetic_root).load_scene("synth000")
    rng = random.Random(0)
    checked = 0
    for sample in _samples(shards)[:6]:
        decoded = decode_sample(sample)
        record = decoded.record
        if record.scene != "synth000":
            continue
        _, i, j = record.key.split("__")
        views = [scene.views[int(i)], scene.views[int(j)]]
        crops = [[rng.randrange(0, 40), rng.randrange(0, 30), 0, 0] for _ in views]
        for crop, view in zip(crops, views, strict=True):
            crop[2], crop[3] = view.camera.width - rng.randrange(0, 40), view.camera.height - rng.randrange(0, 30)
        box0, box1, o0, o1 = crop_labels(record, decoded.depths, crops)
        # Truth: datagen on views whose image *is* the crop (shifted K, cropped full-resolution depth).
        cropped, depths = [], []
        for (x0, y0, x1, y1), view in zip(crops, views, strict=True):
            camera = view.camera.cropped(x0, y0, x1, y1)
            cropped.append(View(view.name, view.image_path, camera, view.cam_from_world))
            depths.append(view.load_depth()[y0:y1, x0:x1])
        truth = dense_overlap(
            *cropped,
            *(sample_depth(d, v.camera, 1) for d, v in zip(depths, cropped, strict=True)),
            *depths,
            record.depth_tolerance,
        )
        if truth.box0 is None or truth.box1 is None:
            continue
        offsets = [np.array(c[:2] * 2, float) for c in crops]
        assert np.abs(box0 - offsets[0] - truth.box0).max() <= 1.0
        assert np.abs(box1 - offsets[1] - truth.box1).max() <= 1.0
        assert abs(o0 - truth.overlap0) < 0.02 and abs(o1 - truth.overlap1) < 0.02
        checked += 1
    assert checked >= 2


def test_crops_change_the_labels_consistently(shards):
    processor = PairProcessor(128, 128, Augmentation(crop_prob=1.0, min_crop=0.5, photometric_prob=1.0))
    rng = random.Random(1)
    changed = 0
    for sample in _samples(shards)[:8]:
        decoded = decode_sample(sample)
        out = processor(decoded, rng)
        for k in "01":
            w, h = out[f"size{k}"].tolist()
            x0, y0, x1, y1 = out[f"box{k}"].tolist()
            assert 0 <= x0 < x1 <= w + 1e-3 and 0 <= y0 < y1 <= h + 1e-3
            assert out[f"mask{k}"][: int(h), : int(w)].all() and not out[f"mask{k}"].sum() > w * h
        changed += abs(out["overlap0"] - decoded.record.overlap0) > 1e-3
    assert changed > 0


def test_zoom_crops_put_one_image_inside_the_other_at_a_large_scale_change(shards):
    from oetr.geometry.boxes import scale_ratio
    from training.augment import zoom_crop

    rng = random.Random(0)
    for _ in range(50):  # a window 2-8 times smaller, inside the image, centred in the box where it can be
        x0, y0, x1, y1 = zoom_crop((256, 192), [100, 50, 180, 120], rng, (2.0, 8.0))
        assert 0 <= x0 < x1 <= 256 and 0 <= y0 < y1 <= 192
        assert 256 / 8 - 1 <= x1 - x0 <= 256 / 2 + 1 and abs((x1 - x0) / (y1 - y0) - 256 / 192) < 0.1
    aug = Augmentation(crop_prob=0.0, zoom_prob=1.0, zoom_range=(3.0, 6.0), photometric_prob=0.0, swap_prob=0.0)
    processor = PairProcessor(128, 128, aug)
    zoomed = 0
    for sample in _samples(shards)[:12]:
        decoded = decode_sample(sample)
        out = processor(decoded, rng)
        crops = [out[f"crop{k}"].numpy() for k in "01"]
        small = [k for k in (0, 1) if (crops[k][2] - crops[k][0]) < decoded.record.size0[0] / 2.5]
        if not small:
            continue  # the window's overlap fell short: the pair is left as stored
        zoomed += 1
        k = small[0]
        assert out[f"overlap{k}"] >= aug.zoom_min_overlap  # the window lies (mostly) inside the other image
        boxes = [out["box0"].numpy(), out["box1"].numpy()]
        assert scale_ratio(*boxes) > 2  # the other image sees it at a fraction of its size
    assert zoomed >= 4


def _shard_with_bad_samples(shards: Path, dest: Path) -> Path:
    """A shard holding a truncated JPEG, a meta.json without box0, then a good sample."""
    good = _samples(shards)[:3]
    broken = {**good[1], "image0.jpg": good[1]["image0.jpg"][:100]}
    meta = json.loads(good[2]["meta.json"])
    del meta["box0"]
    no_box = {**good[2], "meta.json": json.dumps(meta).encode()}
    dest.mkdir()
    path = dest / "bad-000000.tar"
    with wds.TarWriter(str(path), encoder=False) as writer:
        for sample in (broken, no_box, good[0]):
            writer.write({k: v for k, v in sample.items() if not k.startswith("__") or k == "__key__"})
    return path


def test_corrupt_samples_are_skipped_and_counted(shards, tmp_path):
    path = _shard_with_bad_samples(shards, tmp_path / "bad")
    dataset = ShardPairs(
        [str(path)], PairProcessor(96, 96), batch_size=1, seed=0, rank=0, world_size=1, train=False, total_samples=1
    )
    batches = list(dataset)  # the skips are counted on the next batch out
    assert [b["key"] for b in batches] == [[json.loads(_samples(shards)[0]["meta.json"])["key"]]]
    assert int(batches[0]["skipped"]) == 2


def test_report_skips_and_counts_corrupt_samples(shards, tmp_path):
    from oetr.eval.box_report import predict_split
    from oetr.model import OETR

    path = _shard_with_bad_samples(shards, tmp_path / "bad")
    rows, skipped = predict_split(OETR("small").eval(), [str(path)], long_side=96, max_pairs=None)
    assert len(rows) == 1 and sum(skipped.values()) == 2


def test_corrupt_depth_is_a_skipped_sample(shards, tmp_path):
    """A truncated depth map, one of another size than the record says, or a box of non-numbers
    is skipped and counted."""
    good = _samples(shards)[:4]
    small = io.BytesIO()
    np.save(small, np.ones((4, 4), np.float16))
    meta = json.loads(good[3]["meta.json"])
    meta["box0"][0] = None
    bad = [
        {**good[1], "depth0.npy": good[1]["depth0.npy"][:60]},
        {**good[2], "depth1.npy": small.getvalue()},
        {**good[3], "meta.json": json.dumps(meta).encode()},
    ]
    path = tmp_path / "bad-depth-000000.tar"
    with wds.TarWriter(str(path), encoder=False) as writer:
        for sample in (*bad, good[0]):
            writer.write({k: v for k, v in sample.items() if not k.startswith("__") or k == "__key__"})
    dataset = ShardPairs(
        [str(path)], PairProcessor(96, 96), batch_size=1, seed=0, rank=0, world_size=1, train=False, total_samples=1
    )
    batches = list(dataset)
    assert [b["key"] for b in batches] == [[json.loads(good[0]["meta.json"])["key"]]]
    assert int(batches[0]["skipped"]) == 3


def test_fast_dev_run_fit_and_checkpoint_loads(shards, tmp_path):
    assert (
        train_main(_fit_args(shards, tmp_path / "run", "--trainer.fast_dev_run=2", "--model.guided_val_pairs=2")) == 0
    )
    assert train_main(_fit_args(shards, tmp_path / "full")) == 0
    ckpt = tmp_path / "full" / "checkpoints" / "last.ckpt"
    model = OETR.from_checkpoint(ckpt)
    assert model.conf.dim == OETR("small").conf.dim
    assert model.conf.long_side == 128  # the resolution it was trained at
    state = torch.load(ckpt, weights_only=True)
    assert state["global_step"] == 4  # 8 samples / batch 2


def test_resume_continues_the_global_step(shards, tmp_path):
    root = tmp_path / "run"
    assert train_main(_fit_args(shards, root)) == 0
    ckpt = root / "checkpoints" / "last.ckpt"
    assert torch.load(ckpt, weights_only=True)["global_step"] == 4
    assert train_main([*_fit_args(shards, root, "--trainer.max_epochs=2"), f"--ckpt_path={ckpt}"]) == 0
    resumed = torch.load(ckpt, weights_only=True)
    assert resumed["global_step"] == 8 and resumed["epoch"] == 1  # saved after epoch 1's validation
    assert resumed["lr_schedulers"][0]["last_epoch"] == 8  # a per-step schedule


class _RecordLearningRate(pl.Callback):
    def __init__(self):
        self.rates = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.rates.append(trainer.optimizers[0].param_groups[0]["lr"])  # the rate this step uses


def _fit_recording_rates(shards: Path, root: Path, epochs: int, ckpt_path=None, batch_size: int = 2) -> list[float]:
    record = _RecordLearningRate()
    trainer = pl.Trainer(
        accelerator="cpu", max_epochs=epochs, default_root_dir=root, logger=False, enable_progress_bar=False,
        reload_dataloaders_every_n_epochs=1, limit_val_batches=0, enable_model_summary=False, callbacks=[record],
    )  # fmt: skip
    module = OETRModule(lr=1e-3, warmup_steps=2, milestones=[1], gamma=0.1, panel_every_n_steps=0)
    data = ShardDataModule(str(shards), batch_size=batch_size, resize=96, pad_to=96, epoch_samples=8, num_workers=0)
    trainer.fit(module, data, ckpt_path=ckpt_path)
    return record.rates


def test_learning_rate_follows_warmup_and_milestones_exactly_and_across_a_resume(shards, tmp_path):
    rates = _fit_recording_rates(shards, tmp_path / "whole", epochs=2)
    # 4 steps an epoch; warm-up over 2 steps; the milestone at epoch 1 applies from its first step.
    np.testing.assert_allclose(rates, [5e-4, 1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 1e-4], rtol=1e-9)
    _fit_recording_rates(shards, tmp_path / "part", epochs=1)
    ckpt = next((tmp_path / "part").rglob("*.ckpt"))
    np.testing.assert_allclose(_fit_recording_rates(shards, tmp_path / "resumed", 2, ckpt), rates[4:], rtol=1e-9)
    # Epoch 0 at batch 4 (2 steps), resumed at batch 2 (4 steps): the milestone holds for all of epoch 1.
    _fit_recording_rates(shards, tmp_path / "part4", epochs=1, batch_size=4)
    ckpt = next((tmp_path / "part4").rglob("*.ckpt"))
    np.testing.assert_allclose(_fit_recording_rates(shards, tmp_path / "other", 2, ckpt), [1e-4] * 4, rtol=1e-9)


def test_last_checkpoint_is_the_latest_even_when_validation_does_not_improve(shards, tmp_path):
    root = tmp_path / "flat"
    assert train_main(_fit_args(shards, root, "--trainer.max_epochs=2", "--model.lr=0")) == 0  # IoU cannot improve
    checkpoints = root / "checkpoints"
    assert torch.load(checkpoints / "last.ckpt", weights_only=True)["global_step"] == 8
    best = list(checkpoints.glob("epoch*.ckpt"))
    assert len(best) == 1 and best[0].name.startswith("epoch00")  # the best stays the first


def test_fine_tuning_starts_from_the_given_weights_and_refuses_another_network(shards, tmp_path):
    start = OETR("small")
    with torch.no_grad():
        for p in start.parameters():
            p.normal_()  # unlike any initialisation
    start.save_checkpoint(tmp_path / "start.pt")
    module = OETRModule(model="small", init_weights=str(tmp_path / "start.pt"))
    for key, value in start.state_dict().items():
        torch.testing.assert_close(module.model.state_dict()[key], value, rtol=0, atol=0)
    assert train_main(_fit_args(shards, tmp_path / "tuned", f"--model.init_weights={tmp_path / 'start.pt'}")) == 0
    tuned = OETR.from_checkpoint(tmp_path / "tuned" / "checkpoints" / "last.ckpt")
    assert not torch.equal(tuned.state_dict()["center_head.conv.weight"], start.state_dict()["center_head.conv.weight"])
    with pytest.raises(InitWeightsError, match=r"start\.pt: init_weights hold the 'small' network, not the one of"):
        OETRModule(model={**OETR("small").conf.to_dict(), "dim": 32}, init_weights=str(tmp_path / "start.pt"))


def test_init_weights_may_hold_another_long_side(tmp_path):
    """A training checkpoint holds the size it was trained at (``--data.resize``); no weight depends on it."""
    start = OETR({**OETR("small").conf.to_dict(), "long_side": 128})
    start.save_checkpoint(tmp_path / "trained.ckpt")
    module = OETRModule(model="small", init_weights=str(tmp_path / "trained.ckpt"))
    torch.testing.assert_close(module.model.state_dict(), start.state_dict(), rtol=0, atol=0)


@pytest.mark.parametrize("weights", ["shipped", "lite.pt", "own.pt"])
def test_init_weights_of_another_network_are_one_line_naming_file_and_network(tmp_path, capsys, weights):
    """The shipped model, a lite checkpoint or one of a network of its own, to fine-tune the ``small`` preset:
    one line naming the file and the network it holds, exit status 2, nothing built."""
    if weights == "lite.pt":
        OETR("lite").save_checkpoint(tmp_path / weights)
    elif weights == "own.pt":
        OETR({**OETR("small").conf.to_dict(), "dim": 32}).save_checkpoint(tmp_path / weights)
    path = SHIPPED_WEIGHTS if weights == "shipped" else tmp_path / weights
    value = weights if weights == "shipped" else path
    held = "another network" if weights == "own.pt" else "the 'lite' network"
    args = ["fit", "-c", str(CONFIG), "--data.shards=unused", f"--trainer.default_root_dir={tmp_path / 'run'}"]
    assert train_main([*args, "--model.model=small", f"--model.init_weights={value}"]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {path}: init_weights hold {held}, not the one of model='small'\n", err
    assert not (tmp_path / "run").exists()


class _Payload:
    """A pickle that, unpickled, would write a file: never to be run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "ran"))


@pytest.mark.parametrize("kind", ["missing", "empty", "garbage", "truncated", "pickle", "other-zip"])
def test_a_ckpt_path_that_is_not_a_checkpoint_is_one_line_naming_it(tmp_path, capsys, kind):
    ckpt = tmp_path / "bad.ckpt"
    if kind == "empty":
        ckpt.write_bytes(b"")
    elif kind == "garbage":
        ckpt.write_bytes(b"garbage" * 100)
    elif kind == "truncated":
        OETR("small").save_checkpoint(ckpt)
        ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    elif kind == "pickle":
        ckpt.write_bytes(pickle.dumps(_Payload(tmp_path / "marker")))
    elif kind == "other-zip":
        torch.save({"epoch": 3}, ckpt)
    args = ["fit", "-c", str(CONFIG), "--data.shards=unused", f"--trainer.default_root_dir={tmp_path / 'run'}"]
    assert train_main([*args, f"--ckpt_path={ckpt}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {ckpt}: ") and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "marker").exists() and not (tmp_path / "run").exists()


def test_two_process_ddp_on_cpu_runs_equal_steps(shards, tmp_path):
    root = tmp_path / "ddp"
    args = _fit_args(
        shards,
        root,
        "--trainer.devices=2",
        "--trainer.strategy=ddp",
        "--data.epoch_samples=12",
        "--trainer.callbacks+=training.callbacks.RankSummary",
    )
    result = subprocess.run([sys.executable, "-m", "training.cli", *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    summaries = [json.loads((root / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert summaries[0]["world_size"] == 2
    assert summaries[0]["global_step"] == summaries[1]["global_step"] == 3  # ceil(12 / (2 * 2))
    assert summaries[0]["train_batches"] == summaries[1]["train_batches"] == 3


@pytest.mark.parametrize(("extra", "threads"), [((), 1), (("--threads=2",), 2)])
def test_threads_reach_torch_in_the_training_process_and_loader_workers_run_one(
    shards, tmp_path, monkeypatch, extra, threads
):
    """The config's ``threads`` (tiny-cpu.yaml: 1) or ``--threads`` is torch's count in the process that
    trains, whatever it was before; each loader worker runs one thread (PyTorch's worker loop sets it)."""
    seen, training_step = [], OETRModule.training_step

    def noting_collate(samples, skipped):  # runs in the loader worker
        return {
            **collate(samples, skipped),
            "threads": (torch.utils.data.get_worker_info().id, torch.get_num_threads()),
        }

    def noting_step(self, batch, batch_idx):
        seen.append((torch.get_num_threads(), tuple(batch.pop("threads"))))
        return training_step(self, batch, batch_idx)

    monkeypatch.setattr("training.data.collate", noting_collate)
    monkeypatch.setattr(OETRModule, "training_step", noting_step)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # restored after the test; use_threads sets it
    torch.set_num_threads(3 - threads)  # the autouse one_torch_thread fixture restores it
    args = _fit_args(shards, tmp_path, "--data.num_workers=1", "--trainer.limit_val_batches=0", *extra)
    assert train_main(args) == 0
    assert seen and all(s == (threads, (0, 1)) for s in seen), seen
    assert os.environ["OMP_NUM_THREADS"] == str(threads)  # what Lightning's DDP launchers keep in every rank


def test_print_config():
    result = subprocess.run(
        [sys.executable, "-m", "training.cli", "fit", "-c", str(CONFIG), "--print_config"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "reload_dataloaders_every_n_epochs: 1" in result.stdout and "model: small" in result.stdout
    assert "\nthreads: 1\n" in result.stdout


def test_depth_in_shards_is_float16_with_unit(shards):
    sample = _samples(shards)[0]
    depth = np.load(io.BytesIO(sample["depth0.npy"]))
    meta = json.loads(sample["meta.json"])
    assert depth.dtype == np.float16 and list(depth.shape[::-1]) == meta["depth_size0"]
    image = cv2.imdecode(np.frombuffer(sample["image0.jpg"], np.uint8), cv2.IMREAD_COLOR)
    assert list(image.shape[1::-1]) == meta["size0"]


@pytest.mark.parametrize("flip", [0.0, 1.0])
def test_intrinsics_and_pose_follow_crops_resizes_swaps_and_flips(shards, flip):
    """A surface point seen in both stored images lands where the processed K0, K1, T_0to1 say."""
    processor = PairProcessor(
        128, 128, Augmentation(crop_prob=1.0, photometric_prob=0.0, swap_prob=1.0, flip_prob=flip)
    )
    sample = decode_sample(_samples(shards)[0])
    record, depths = sample.record, sample.depths
    out = processor(sample, random.Random(3))
    assert bool(out["flipped"]) == bool(flip)
    # out's image 0 is the stored image 1 (swapped): take a valid depth pixel of stored image 1.
    (w, h), (wd, hd) = record.size1, record.depth_size1
    rows, cols = np.nonzero(depths[1] > 0)
    pick = len(rows) // 2
    xy_stored = np.array([(cols[pick] + 0.5) * w / wd, (rows[pick] + 0.5) * h / hd])
    z = float(depths[1][rows[pick], cols[pick]])
    point1 = z * np.linalg.inv(np.array(record.K1)) @ [*xy_stored, 1]  # camera-1 coordinates
    mirror = np.diag([-1.0, 1.0, 1.0]) if flip else np.eye(3)

    def processed(xy_stored, k):  # stored-image pixel -> processed image k's pixel
        crop, size = out[f"crop{k}"].numpy(), out[f"size{k}"].numpy()
        xy = (xy_stored - crop[:2]) * size / (crop[2:] - crop[:2])
        return np.array([size[0] - xy[0], xy[1]]) if flip else xy

    K_out0, K_out1, T = out["K0"].numpy(), out["K1"].numpy(), out["T_0to1"].numpy()
    q = mirror @ point1  # the point in processed camera 0's (possibly mirrored) frame
    np.testing.assert_allclose(K_out0 @ q / q[2], [*processed(xy_stored, 0), 1], atol=1e-6)
    assert K_out0[0, 0] > 0 and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # Into the other processed image: through T and K_out1, and through the stored geometry
    # followed by image 1's crop, resize and mirror: the same pixel.
    p = T[:3, :3] @ q + T[:3, 3]
    p_stored = (np.linalg.inv(np.array(record.T_0to1)) @ [*point1, 1])[:3]  # stored camera 0
    stored = (np.array(record.K0) @ p_stored)[:2] / p_stored[2]
    np.testing.assert_allclose((K_out1 @ p)[:2] / p[2], processed(stored, 1), atol=1e-6)


def test_validation_loss_is_the_mean_over_valid_pairs_whatever_the_batching(shards):
    module = OETRModule("small")
    dm = ShardDataModule(str(shards), batch_size=4, resize=96, pad_to=96, num_workers=0)
    batch = next(iter(dm.val_dataloader()))
    valid = batch["valid"].bool()
    with torch.no_grad():
        expected = module.loss(module(batch), batch["box0"], batch["box1"], valid)["total"]
        one_pair = {k: v[:1] if isinstance(v, torch.Tensor) and v.ndim else v for k, v in batch.items()}
        placeholders = {**batch, "valid": torch.zeros_like(batch["valid"])}
        for b in (batch, placeholders):  # a placeholder batch has no pair, so no weight in the mean
            module.validation_step(b, batch_idx=1)
        assert module.val_metrics["loss"].compute() == pytest.approx(float(expected), rel=1e-5)
        module.validation_step(one_pair, batch_idx=1)
        single = module.loss(module(one_pair), one_pair["box0"], one_pair["box1"], one_pair["valid"].bool())["total"]
    pairs = int(valid.sum())
    weighted = (float(expected) * pairs + float(single)) / (pairs + 1)
    assert module.val_metrics["loss"].compute() == pytest.approx(weighted, rel=1e-5)


def test_validation_matches_pairs_plain_and_guided(shards):
    module = OETRModule("small", guided_val_pairs=3)
    dm = ShardDataModule(str(shards), batch_size=4, resize=160, pad_to=160, num_workers=0)
    batch = next(iter(dm.val_dataloader()))
    with torch.no_grad():
        pred = module(batch)
    module._match_pairs(batch, pred, batch["valid"].bool())
    assert len(module._pose_errors["plain"]) == len(module._pose_errors["guided"]) == 3
    errors = {mode: np.array(e) for mode, e in module._pose_errors.items()}
    for e in errors.values():  # degrees, or inf where no pose could be estimated
        assert ((e >= 0) & (e <= 180) | np.isinf(e)).all(), e
    good = errors["plain"] < 30
    assert good.any(), errors["plain"]  # observed: one of the three pairs at 13.6 degrees at 160 px
    # Measured against the batch's ground truth: against a pose turned 30 degrees further, the rotation
    # error of the same estimate is at least 30 - e (triangle inequality), and so is the pose error.
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.deg2rad(30.0), 0.0]))[0]
    turned = {**batch, "T_0to1": torch.as_tensor(turn, dtype=batch["T_0to1"].dtype) @ batch["T_0to1"]}
    module._pose_errors = {"plain": [], "guided": []}
    module._match_pairs(turned, pred, batch["valid"].bool())
    wrong = np.array(module._pose_errors["plain"])
    assert (wrong[good] >= 30 - errors["plain"][good] - 1e-6).all(), (errors["plain"], wrong)
    assert (wrong[good] != errors["plain"][good]).all()  # an error blind to the ground truth fails here


def test_loader_evidence_is_what_the_network_computes_itself(shards):
    """The lite network's correspondence evidence from the loader's workers (augmented images, square
    padding) = the evidence the network computes from the batch itself: same boxes either way."""
    processor = PairProcessor(160, 192, Augmentation(crop_prob=0.5, photometric_prob=1.0, flip_prob=0.5), True)
    samples = [processor(decode_sample(raw), random.Random(k)) for k, raw in enumerate(_samples(shards)[:3])]
    for sample in samples:
        assert sample["evidence0"].shape == (6, 24, 24) and sample["evidence1"].shape == (6, 24, 24)
        w = int(sample["size0"][0])
        assert (sample["evidence0"][:, :, -(-w // 8) :] == 0).all()  # nothing outside the image's cells
    assert sum(float(s["evidence0"][0].sum()) for s in samples) > 0  # the pairs match: evidence exists
    torch.manual_seed(0)
    module = OETRModule(model="lite").eval()
    batch = {
        k: torch.stack([s[k] for s in samples])
        for k in ("image0", "image1", "mask0", "mask1", "evidence0", "evidence1")
    }
    with torch.no_grad():
        given = module(batch)
        computed = module({k: v for k, v in batch.items() if not k.startswith("evidence")})
    torch.testing.assert_close(given["box0"], computed["box0"])
    torch.testing.assert_close(given["box1"], computed["box1"])


def test_the_official_weights_fine_tune(shards, tmp_path):
    """``--model.model=official --model.init_weights=oetr.pth``: the official network starts from the official
    file, is fed its own normalisation, and trains."""
    from official_checkpoint import write_official_checkpoint

    official = write_official_checkpoint(tmp_path / "oetr.pth")
    module = OETRModule(model="official", init_weights=str(official))
    for key, value in OETR.from_checkpoint(official).state_dict().items():
        torch.testing.assert_close(module.model.state_dict()[key], value, rtol=0, atol=0)
    assert module.mean.flatten().tolist() == pytest.approx([0.45] * 3)
    extra = ["--model.model=official", f"--model.init_weights={official}", "--data.epoch_samples=2"]
    extra += ["--data.batch_size=1", "--trainer.limit_val_batches=1"]
    assert train_main(_fit_args(shards, tmp_path / "tuned", *extra)) == 0
    tuned = OETR.from_checkpoint(tmp_path / "tuned" / "checkpoints" / "last.ckpt")
    assert tuned.conf.architecture == "official"
