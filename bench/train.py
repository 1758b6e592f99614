"""Is the model or the loader the bottleneck? Loader throughput beside the training step rate.

Measures, in one run on the same shards and with one training config's settings (preset, input
size, batch size, augmentation, precision): samples/s of the training loader with 0, 1 and 2
worker processes (decoding, crops with exact label recomputation, photometric jitter, resizing,
padding), and samples/s of training steps (forward, loss, backward, AdamW) on batches already in
memory. One more loader line crops every image, the worst case of the label recomputation. The
aim is a loader at least 2x faster than the step.

Then training as ``oetr-train fit -c CONFIG`` runs it (the same CLI, a fresh process per case, default
allocator): steps/s after a few warm-up steps, loader waits included, validation off, with the config's
``threads`` and ``data.num_workers`` and with torch's default threads (one per core), on a quiet machine and
on a busy one (``--spinners`` processes the bench starts, each spinning a core); cases alternate over
``--rounds``; each figure is the median with the range, and the ratio of the two settings is taken per round.
``--threads``/``--workers`` time a grid instead.

    python bench/train.py [-c training/configs/tiny-cpu.yaml] [--shards demo/shards] [--rounds 3] [--spinners 2]
        [--threads 1 2 --workers 0 1 2] [--no-loader]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import lightning.pytorch as pl
import torch
import yaml

from datagen.build.run import BuildSettings, run_build
from datagen.synth.generate import SynthSettings, write_synthetic
from training.augment import Augmentation
from training.cli import OETRTrainCLI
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
    threads: int | None
    workers: int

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
            threads=config.get("threads"),
            workers=data.get("num_workers", 2),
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


class StepClock(pl.Callback):
    """Training steps per second from the end of step ``warmup`` on (loader waits included); stops the fit
    ``steps`` steps or ``seconds`` later, whichever comes first. ``threads``: torch's count while training."""

    def __init__(self, warmup: int, steps: int, seconds: float):
        self.warmup, self.steps, self.seconds = warmup, steps, seconds
        self.start: float | None = None
        self.rate: float | None = None
        self.threads: int | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        self.threads = torch.get_num_threads()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        now, done = time.perf_counter(), trainer.global_step - self.warmup
        if done == 0:
            self.start = now
        elif done > 0 and self.start is not None and (done >= self.steps or now - self.start >= self.seconds):
            self.rate = done / (now - self.start)
            trainer.should_stop = True


def _fit(config: Path, shards: str, threads: int | None, workers: int, clock: StepClock, connection) -> None:
    """One ``oetr-train fit`` (in a fresh process), validation and progress bar off, into a temporary run folder
    (which the parent sends); its output goes to ``fit.log`` there."""
    root = Path(connection.recv())
    with (root / "fit.log").open("w") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    args = [
        "fit",
        "-c",
        str(config),
        f"--threads={'null' if threads is None else threads}",
        f"--data.shards={shards}",
        f"--data.num_workers={workers}",
        f"--trainer.default_root_dir={root}",
        f"--trainer.logger.init_args.save_dir={root}",
        "--trainer.limit_val_batches=0",
        "--trainer.enable_progress_bar=false",
    ]
    OETRTrainCLI(OETRModule, ShardDataModule, args=args, trainer_defaults={"callbacks": [clock]})
    connection.send((clock.rate, clock.threads))


def fit_rate(config: Path, shards: str, threads: int | None, workers: int, clock: StepClock) -> tuple[float, int]:
    """(steps/s, torch threads) of ``oetr-train fit -c config`` with ``threads`` (``None``: torch's default)
    and ``workers`` loader workers, in a fresh process."""
    context = mp.get_context("spawn")
    ours, theirs = context.Pipe()
    process = context.Process(target=_fit, args=(config, shards, threads, workers, clock, theirs))
    with tempfile.TemporaryDirectory() as root:
        process.start()
        ours.send(root)
        process.join()
        result = ours.recv() if process.exitcode == 0 and ours.poll() else None
        if result is None or result[0] is None:
            tail = "\n".join((Path(root) / "fit.log").read_text().splitlines()[-20:])
            raise RuntimeError(f"the fit with threads {threads}, {workers} worker(s) timed nothing:\n{tail}")
    return result


@contextmanager
def spinners(count: int):
    """``count`` other processes, each keeping a core busy (a second job, another user), for the block."""
    processes = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        time.sleep(0.5 if count else 0.0)
        yield
    finally:
        for process in processes:
            process.kill()
            process.wait()


def _load() -> str:
    return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def bench_fit(config: Path, shards: str, s: Settings, args: argparse.Namespace) -> None:
    """Steps/s of ``oetr-train fit`` per thread and worker setting, quiet and busy, rounds alternating."""
    if args.threads or args.workers:
        cases = [(t, w) for t in args.threads or [s.threads] for w in args.workers or [s.workers]]
    else:
        cases = list(dict.fromkeys([(s.threads, s.workers), (None, s.workers)]))  # one, if the config sets none
    conditions = ("quiet", f"busy ({args.spinners} spinning)")
    rates: dict = {(case, c): [] for case in cases for c in conditions}
    used: dict = {}
    print(f"\noetr-train fit -c {config.name} as users run it: steps/s after {args.warmup} warm-up steps")
    for round_ in range(args.rounds):
        for condition, count in zip(conditions, (0, args.spinners), strict=True):
            with spinners(count):
                for case in cases if round_ % 2 == 0 else cases[::-1]:
                    clock = StepClock(args.warmup, args.fit_steps, args.fit_seconds)
                    rate, used[case] = fit_rate(config, shards, *case, clock)
                    rates[case, condition].append(rate)
                    print(f"  round {round_ + 1} {condition:20s} {_case_name(case, used[case]):38s} "
                          f"{rate:6.2f} steps/s  ({_load()})")  # fmt: skip
    print(f"\n  {'median (range) of ' + str(args.rounds) + ' rounds':38s}" + "".join(f"{c:>22s}" for c in conditions))
    for case in cases:
        quiet, busy = (rates[case, c] for c in conditions)
        print(f"  {_case_name(case, used[case]):38s}{_spread(quiet):>22s}{_spread(busy):>22s}  "
              f"busy/quiet {statistics.median(busy) / statistics.median(quiet):.2f}")  # fmt: skip
    if len(cases) == 2 and not (args.threads or args.workers):
        chosen, default = cases  # side by side: each round's ratio
        ratios = [[a / b for a, b in zip(rates[chosen, c], rates[default, c], strict=True)] for c in conditions]
        print(f"  {'config / torch default, per round':38s}" + "".join(f"{_spread(r) + 'x':>22s}" for r in ratios))
    print(f"  ({_load()}, batch {s.batch_size})")


def _case_name(case: tuple[int | None, int], threads: int) -> str:
    chosen, workers = case
    return f"threads {threads}{'' if chosen else ' (torch default)'}, {workers} worker(s)"


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-c", "--config", type=Path, default=DEFAULT_CONFIG, help="a training config (data, model)")
    parser.add_argument("--shards", help="a datagen build folder (default: build a small synthetic one)")
    parser.add_argument("--batches", type=int, default=12, help="batches timed per measurement")
    parser.add_argument("--no-loader", action="store_true", help="only the oetr-train fit figures")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the fit cases, alternating")
    parser.add_argument("--spinners", type=int, default=2, help="busy-spinning processes of the busy case")
    parser.add_argument("--warmup", type=int, default=3, help="fit steps before the clock starts")
    parser.add_argument("--fit-steps", type=int, default=30, help="fit steps timed per case ...")
    parser.add_argument("--fit-seconds", type=float, default=60.0, help="... or fewer, after this many seconds")
    parser.add_argument("--threads", type=int, nargs="*", help="a grid of torch threads (with --workers)")
    parser.add_argument("--workers", type=int, nargs="*", help="a grid of loader workers (with --threads)")
    args = parser.parse_args()
    s = Settings.from_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        shards = args.shards
        if shards is None:
            root = Path(tmp) / "synthetic"
            print("rendering and building a small synthetic dataset ...")
            write_synthetic(root, SynthSettings(scenes=3, views=8, long_side=max(320, s.resize)), progress=False)
            run_build(BuildSettings("synthetic", str(root), pairs_per_scene=40), Path(tmp) / "shards", progress=False)
            shards = str(Path(tmp) / "shards")
        if not args.no_loader:
            bench_loader(args, shards, s)
        bench_fit(args.config, shards, s, args)


def bench_loader(args: argparse.Namespace, shards: str, s: Settings) -> None:
    """Loader throughput with 0, 1 and 2 workers beside the training step, on the config's torch threads."""
    before = torch.get_num_threads()
    torch.set_num_threads(s.threads or before)  # not use_threads: the fit cases' processes get torch's default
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
    torch.set_num_threads(before)


if __name__ == "__main__":
    main()
