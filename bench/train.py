"""Is the model or the loader the bottleneck? Loader throughput beside the training step rate.

Measures, in one run on the same shards and settings: samples/s of the training loader with 0, 1
and 2 worker processes (decoding, crops with exact label recomputation, photometric jitter,
resizing, padding), and samples/s of training steps (forward, loss, backward, AdamW) on batches
already in memory. The aim is a loader at least 2x faster than the step.

    python bench/train.py [--shards demo/shards] [--preset small --resize 256 --batch-size 8]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from datagen.build import BuildConfig, run_build
from datagen.sources.synthetic import SynthConfig, write_synthetic
from training.data import ShardDataModule
from training.module import OETRModule


def loader_rate(shards: str, workers: int, batches: int, args) -> float:
    dm = ShardDataModule(
        shards,
        batch_size=args.batch_size,
        resize=args.resize,
        pad_to=args.resize,
        epoch_samples=args.batch_size * (batches + 2),
        num_workers=workers,
    )
    iterator = iter(dm.train_dataloader())
    next(iterator)  # worker start-up and the shuffle buffer's first fill are not throughput
    next(iterator)
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * args.batch_size / (time.perf_counter() - start)


def step_rate(shards: str, steps: int, args) -> float:
    dm = ShardDataModule(
        shards,
        batch_size=args.batch_size,
        resize=args.resize,
        pad_to=args.resize,
        epoch_samples=args.batch_size * (steps + 1),
        num_workers=0,
    )
    batches = list(dm.train_dataloader())
    module = OETRModule(args.preset)
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-4)

    def step(batch):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            pred = module(batch)
        loss = module.loss(pred, batch["box0"], batch["box1"], batch["valid"])["total"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    step(batches[0])  # warm-up
    start = time.perf_counter()
    for batch in batches[1:]:
        step(batch)
    return steps * args.batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", help="a datagen build folder (default: build a small synthetic one)")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--resize", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=12, help="batches timed per measurement")
    parser.add_argument("--bf16", action="store_true", help="training steps under bf16 autocast")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        shards = args.shards
        if shards is None:
            root = Path(tmp) / "synthetic"
            print("rendering and building a small synthetic dataset ...")
            write_synthetic(root, SynthConfig(scenes=3, views=8, long_side=320), progress=False)
            run_build(BuildConfig("synthetic", str(root), pairs_per_scene=40), Path(tmp) / "shards", progress=False)
            shards = str(Path(tmp) / "shards")
        print(
            f"\n{args.preset} preset, {args.resize} px, batch {args.batch_size}, torch threads "
            f"{torch.get_num_threads()}, {'bf16' if args.bf16 else 'fp32'}"
        )
        steps = step_rate(shards, args.batches, args)
        print(f"  training step        {steps:7.1f} samples/s")
        for workers in (0, 1, 2):
            rate = loader_rate(shards, workers, args.batches, args)
            print(f"  loader, {workers} worker(s)  {rate:7.1f} samples/s  = {rate / steps:4.1f}x the step")


if __name__ == "__main__":
    main()
