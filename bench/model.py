"""Inference time and peak memory of the OETR presets, beside the official network as its code runs it.

    python bench/model.py                                   # the default cases below, fp32
    python bench/model.py --cases official@1216x912 paper@1216x912 --rounds 3   # ratios: min-max of 3 rounds
    python bench/model.py --train --cases small@320x320 paper@640x480 --dtypes fp32 bf16
    python bench/model.py --cases official@640x480 official-weights@640x480 official@1216x912 official-weights@1216x912

Cases are ``NETWORK@WxH`` for one image pair of that size:

* ``official``: the official network as its code builds and runs it (:mod:`official_oetr`: 44.45 M
  parameters, NHWC float images in ``[0, 1]`` normalised inside the call, no masks, ``torch.no_grad``);
  every ratio is against it. Its forward follows the official one statement by statement, so it holds each
  tensor as long as the official code does and its peak memory is the official network's: in fp32 its row
  also gives the peak of the tensors the official code holds, worked out from that code
  (:func:`official_oetr.expected_peak`; the measured growth adds op scratch and the allocator's slack).
* ``official-weights``: the toolkit running the official network (:class:`oetr.model.official.OfficialOETR`,
  the ``official`` case's weights read through the official file's layout) by its ``predict`` at the case's size
  (``resize="long-side"``: the same pixels as the ``official`` case; its folded BatchNorms, channels-last weights
  and inference mode); the aim is at most 0.6x the official time and 0.5x its memory growth;
* ``paper``, ``small``: :meth:`oetr.model.OETR.predict` on uint8 images of that size, at that size, as
  a user calls it (normalisation included; its ResNet trunk with BatchNorm folded into the convolutions,
  :meth:`oetr.model.folding.FoldsBatchNorms.folded`, made in the warm-up call);
* ``lite``, ``shipped`` (the shipped ``lite`` model): the same, at the network's own long side (384 px:
  ``WxH`` is the size of the photos given, which ``predict`` resizes), correspondence evidence included.
  ``shipped@4000x3000`` is a pair of 12-megapixel photos, already decoded: the resizing, the evidence and
  the network, all of what a user's call costs once the JPEGs are read (at the network's size SIFT finds
  419 and 643 keypoints in it, a real Strecha pair 330 and 413; the 640x480 pair is busier: 1024, the cap).

Every case runs in a fresh process with the default allocator and torch's default threads, as a
user's process would (no allocator tuning: glibc's defaults are what users get). Time is the median
of ``--repeats`` calls after one warm-up call; peak memory is the growth of the process's
resident-set high-water mark (``VmHWM``, reset through ``/proc/self/clear_refs``) over its resident
size before the timed calls, on the CPU, or ``torch.cuda.max_memory_allocated`` on a GPU. With
``--train`` it is a training step instead (train mode, OETRLoss, backward) on random tensors.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

CASE_TIMEOUT_S = 900
DEFAULT_CASES = ("official@640x480", "paper@640x480", "official@1216x912", "paper@1216x912", "small@320x240",
                 "shipped@640x480", "shipped@4000x3000")  # fmt: skip


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


class PeakMemory:
    """Peak memory (MiB) of the code run inside ``with``; ``value`` afterwards, ``None`` if unmeasurable."""

    def __init__(self, device: torch.device):
        self.device, self.value = device, None

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.start = torch.cuda.memory_allocated()
        else:
            try:
                Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
                self.start = _status_kib("VmRSS") * 1024
            except OSError:
                self.start = None
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.value = (torch.cuda.max_memory_allocated() - self.start) / 2**20
        elif self.start is not None:
            self.value = (_status_kib("VmHWM") * 1024 - self.start) / 2**20


def _images(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    # Smooth random images with structure, so that the lite network's SIFT pass has work to do.
    base = rng.integers(0, 256, (height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
    image = np.ascontiguousarray(np.kron(base, np.ones((8, 8, 1), np.uint8))[:height, :width])
    shifted = np.ascontiguousarray(np.roll(image, (height // 10, width // 10), axis=(0, 1)))
    return image, shifted


def run_case(case: str, dtype: str, repeats: int, train: bool, queue) -> None:
    """Measure one case in this (fresh) process and put ``(params, ms, mib)`` on ``queue``."""
    from official_oetr import OfficialOETR

    from oetr.model import OETR
    from oetr.model.inference import normalize_image
    from oetr.model.losses import OETRLoss
    from oetr.utils.device import torch_device

    network, size = case.split("@")
    width, height = (int(v) for v in size.split("x"))
    device = torch_device()
    torch.manual_seed(0)
    if network == "shipped":
        model = OETR.pretrained(map_location=device)
    elif network == "official":
        model = OfficialOETR().to(device)
    elif network == "official-weights":
        model = official_weights_network(OfficialOETR()).to(device)
    else:
        model = OETR(network).to(device)
    params = sum(p.numel() for p in model.parameters()) / 1e6
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bf16")
    image0, image1 = _images(width, height)
    if train:
        x0, x1 = (normalize_image(im)[None].repeat(2, 1, 1, 1).to(device) for im in (image0, image1))
        gt = torch.tensor([[0.2 * width, 0.25 * height, 0.7 * width, 0.8 * height]], device=device).repeat(2, 1)
        loss_fn = OETRLoss()

        def call():
            model.train()
            model.zero_grad(set_to_none=True)
            with autocast:
                loss = loss_fn(model(x0, x1), gt, gt)["total"]
            loss.backward()
    elif network == "official":
        x0, x1 = (torch.from_numpy(im)[None].to(device) / 255 for im in (image0, image1))  # as its loader gives them
        model.eval()

        def call():
            with torch.no_grad(), autocast:
                model(x0, x1)
    else:
        model.eval()

        long_side = max(width, height) if model.conf.backbone == "resnet50" else None
        # The official network at the case's size, as the rendition runs (its own square resize: official@640x640).
        options = {"resize": "long-side"} if network == "official-weights" else {}

        def call():
            with autocast:
                model.predict(image0, image1, long_side=long_side, **options)

    def synced():
        call()
        if device.type == "cuda":
            torch.cuda.synchronize()

    synced()  # warm-up: kernel selection, allocator pools
    times = []
    with PeakMemory(device) as peak:
        for _ in range(repeats):
            start = time.perf_counter()
            synced()
            times.append(time.perf_counter() - start)
    queue.put((params, 1000 * statistics.median(times), peak.value))


def official_weights_network(rendition: torch.nn.Module):
    """The toolkit's official network (:class:`oetr.model.official.OfficialOETR`) holding the weights of
    ``rendition`` (an :class:`official_oetr.OfficialOETR`), read as the official file would be."""
    from official_layout import official_state_dict

    from oetr.model import OETR
    from oetr.model.official_weights import toolkit_state_dict

    model = OETR("official")
    model.load_state_dict(toolkit_state_dict(official_state_dict(rendition.state_dict())))
    return model


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=list(DEFAULT_CASES), help="NETWORK@WxH ...")
    parser.add_argument("--dtypes", nargs="+", default=["fp32"], choices=["fp32", "bf16"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--rounds", type=int, default=1, help="run every case this many times, alternating, and sum up the ratios"
    )
    parser.add_argument("--train", action="store_true", help="time a training step (batch 2) instead")
    args = parser.parse_args(argv)
    if args.train and any(case.startswith("official@") for case in args.cases):
        parser.error("--train times our networks only (the official case is its inference code)")
    from official_oetr import expected_peak  # beside this file, as run_case imports it

    cuda = torch.cuda.is_available()
    device = f"CUDA {torch.cuda.get_device_name()}" if cuda else f"CPU, {torch.get_num_threads()} threads"
    memory = "cuda.max_memory_allocated" if torch.cuda.is_available() else "RSS high-water growth (VmHWM)"
    what = "training step, batch 2" if args.train else "inference, one pair"
    print(f"# torch {torch.__version__} on {device}; {what}; median of {args.repeats}; peak memory: {memory}")
    print(f"{'case':<20} {'params':>7} {'dtype':<5} {'ms':>9} {'MiB':>7}  vs official")
    context = mp.get_context("spawn")  # a fresh process per case: no allocator state carried over
    ratios: dict[tuple[str, str], list[tuple[float, float | None]]] = {}
    for round_ in range(args.rounds):
        if args.rounds > 1:
            print(f"# round {round_ + 1} of {args.rounds}; load average {os.getloadavg()[0]:.2f}", flush=True)
        official: dict[tuple[str, str], tuple[float, float]] = {}
        for case in args.cases:
            for dtype in args.dtypes:
                measured = measure(context, case, dtype, args)
                if measured is None:
                    continue
                params, ms, mib = measured
                size = case.split("@")[1]
                ratio = ""
                if case.startswith("official@"):
                    official[(size, dtype)] = (ms, mib)
                    if dtype == "fp32":  # the walk counts 4-byte tensors
                        width, height = (int(v) for v in size.split("x"))
                        ratio = f"its tensors' peak {expected_peak(width, height)[0] / 2**20:.0f} MiB"
                if (size, dtype) in official and not case.startswith("official@"):
                    base_ms, base_mib = official[(size, dtype)]
                    memory = mib / base_mib if mib and base_mib else None
                    ratios.setdefault((case, dtype), []).append((ms / base_ms, memory))
                    ratio = f"time {ms / base_ms:.2f}x" + (f", memory {memory:.2f}x" if memory is not None else "")
                mib_text = f"{mib:7.0f}" if mib is not None else f"{'n/a':>7}"
                print(f"{case:<20} {params:6.2f}M {dtype:<5} {ms:9.1f} {mib_text}  {ratio}", flush=True)
    if args.rounds > 1 and ratios:
        print(f"# against the official case of the same round, over {args.rounds} rounds (min-max):")
        for (case, dtype), values in ratios.items():
            times = [t for t, _ in values]
            memories = [m for _, m in values if m is not None]
            memory = f", memory {min(memories):.2f}-{max(memories):.2f}x" if memories else ""
            print(f"{case:<20} {dtype:<5} time {min(times):.2f}-{max(times):.2f}x{memory}")


def measure(context, case: str, dtype: str, args) -> tuple[float, float, float | None] | None:
    """``(params M, ms, MiB)`` of one case in a fresh process; ``None`` (and a line) if it failed."""
    queue = context.Queue()
    process = context.Process(target=run_case, args=(case, dtype, args.repeats, args.train, queue))
    process.start()
    process.join(CASE_TIMEOUT_S)
    if queue.empty():
        process.kill()
        process.join()
        print(f"{case:<20} failed (exit code {process.exitcode}); see its traceback above", flush=True)
        return None
    measured = queue.get()
    queue.close()
    return measured


if __name__ == "__main__":
    main()
