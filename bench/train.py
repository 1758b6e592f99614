"""Is the model or the loader the bottleneck? Loader throughput beside the training step rate.

Measures, in one run on the same shards and with one training config's settings (preset, input
size, batch size, augmentation, precision): samples/s of the training loader with 0, 1 and 2
worker processes (decoding, crops with exact label recomputation, photometric jitter, resizing,
padding), and samples/s of training steps (forward, loss, backward, AdamW) on batches already in
memory. One more loader line crops every image, the worst case of the label recomputation. The
aim is a loader at least 2x faster than the step.

    python bench/train.py [-c training/configs/tiny-cpu.yaml] [--shards demo/shards]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch
import yaml

from datagen.build.run import BuildConfig, run_build
from datagen.synth.generate import SynthConfig, write_synthetic
from training.augment import Augmentation
from training.data import ShardDataModule
from training.module import OETRModule

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "training" / "configs" / "tiny-cpu.yaml"


@dataclasses.dataclass
class Settings:
    preset: str
    batch_size: int
    resize: int
    pad_to: int
    augmentation: Augmentation
    bf16: bool
    lr: float

    @classmethod
    def from_config(cls, path: Path) -> Settings:
        config = yaml.safe_load(path.read_text())
        data, model = config.get("data", {}), config.get("model", {})
        return cls(
            preset=model.get("model", "small"),
            batch_size=data.get("batch_size", 8),
            resize=data.get("resize", 1200),
            pad_to=data.get("pad_to", 1216),
            augmentation=Augmentation(**(data.get("augmentation") or {})),
            bf16="bf16" in str(config.get("trainer", {}).get("precision", "")),
            lr=model.get("lr", 1e-4),
        )


def _loader(shards: str, s: Settings, batches: int, workers: int, augmentation: Augmentation):
    dm = ShardDataModule(
        shards,
        batch_size=s.batch_size,
        resize=s.resize,
        pad_to=s.pad_to,
        epoch_samples=s.batch_size * batches,
        num_workers=workers,
        augmentation=augmentation,
    )
    return dm.train_dataloader()


def loader_rate(shards: str, s: Settings, batches: int, workers: int, augmentation: Augmentation) -> float:
    iterator = iter(_loader(shards, s, batches + 2, workers, augmentation))
    next(iterator)  # worker start-up and the shuffle buffer's first fill are not throughput
    next(iterator)
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * s.batch_size / (time.perf_counter() - start)


def step_rate(shards: str, s: Settings, steps: int) -> float:
    batches = list(_loader(shards, s, steps + 1, 0, s.augmentation))
    module = OETRModule(s.preset)
    optimizer = torch.optim.AdamW(module.parameters(), lr=s.lr)

    def step(batch):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=s.bf16):
            pred = module(batch)
        loss = module.loss(pred, batch["box0"], batch["box1"], batch["valid"])["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step(batches[0])  # warm-up
    start = time.perf_counter()
    for batch in batches[1:]:
        step(batch)
    return steps * s.batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-c", "--config", type=Path, default=DEFAULT_CONFIG, help="a training config (data, model)")
    parser.add_argument("--shards", help="a datagen build folder (default: build a small synthetic one)")
    parser.add_argument("--batches", type=int, default=12, help="batches timed per measurement")
    args = parser.parse_args()
    s = Settings.from_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        shards = args.shards
        if shards is None:
            root = Path(tmp) / "synthetic"
            print("rendering and building a small synthetic dataset ...")
            write_synthetic(root, SynthConfig(scenes=3, views=8, long_side=max(320, s.resize)), progress=False)
            run_build(BuildConfig("synthetic", str(root), pairs_per_scene=40), Path(tmp) / "shards", progress=False)
            shards = str(Path(tmp) / "shards")
        a = s.augmentation
        print(
            f"\n{args.config.name}: {s.preset} preset, {s.resize} px padded to {s.pad_to}, batch {s.batch_size}, "
            f"{'bf16' if s.bf16 else 'fp32'}, torch threads {torch.get_num_threads()}; augmentation: crops "
            f"{a.crop_prob}, photometric {a.photometric_prob}, swaps {a.swap_prob}"
        )
        steps = step_rate(shards, s, args.batches)
        print(f"  training step                    {steps:7.1f} samples/s")
        for workers in (0, 1, 2):
            rate = loader_rate(shards, s, args.batches, workers, a)
            print(f"  loader, {workers} worker(s)              {rate:7.1f} samples/s = {rate / steps:4.1f}x the step")
        every_crop = dataclasses.replace(a, crop_prob=1.0)
        rate = loader_rate(shards, s, args.batches, 0, every_crop)
        print(f"  loader, 0 workers, every crop    {rate:7.1f} samples/s = {rate / steps:4.1f}x the step")


if __name__ == "__main__":
    main()
