"""Forward and forward+backward time and peak memory of the OETR network, fp32 vs bf16 autocast.

    python bench/model.py                        # small@320, paper@640, paper@1216, batch 2
    python bench/model.py --cases paper@640 --memory-format contiguous

Runs on CUDA when available, else on the CPU (all its threads). Inputs are random ``[B, 3, S, S]``
pairs without padding. "fwd" is inference (eval mode, no grad); "fwd+bwd" a training step without
the optimiser (train mode, OETRLoss, backward). Each timing is the median of its repeats after
one warm-up step. Peak memory is ``torch.cuda.max_memory_allocated`` on a GPU; on the CPU it is the
growth of the process's resident-set high-water mark (``VmHWM``, reset through
``/proc/self/clear_refs`` before each measurement) over the resident size before it; glibc is told
to hand every block of 128 KiB or more straight back to the system when freed, so that the
resident size follows the live tensors instead of what the allocator keeps cached.
"""

from __future__ import annotations

import argparse
import ctypes
import statistics
import time
from pathlib import Path

import torch

from oetr.losses import OETRLoss
from oetr.model import OETR

REPEATS = {320: 5, 640: 2, 1216: 1}  # by input size; fewer for the slow ones


def _release_freed_memory_to_os() -> None:
    """glibc: serve blocks >= 128 KiB by mmap (unmapped on free) and stop trimming lazily."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: the CPU figure then includes cached memory
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 128 * 1024)
    libc.mallopt(m_trim_threshold, 128 * 1024)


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


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def measure(model, loss_fn, size: int, batch: int, dtype, device, channels_last: bool, repeats: int):
    """Returns ``(fwd_ms, fwd_peak_mib, step_ms, step_peak_mib)``."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    x0 = torch.randn(batch, 3, size, size, device=device).contiguous(memory_format=fmt)
    x1 = torch.randn(batch, 3, size, size, device=device).contiguous(memory_format=fmt)
    gt = torch.tensor([[0.2, 0.25, 0.7, 0.8]], device=device).repeat(batch, 1) * size
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bf16")

    def forward():
        model.eval()
        with torch.no_grad(), autocast:
            model(x0, x1)

    def step():
        model.train()
        model.zero_grad(set_to_none=True)
        with autocast:
            loss = loss_fn(model(x0, x1), gt, gt)["total"]
        loss.backward()

    results = []
    for fn in (forward, step):
        fn()  # warm-up: kernel selection, allocator pools
        times = []
        with PeakMemory(device) as peak:
            for _ in range(repeats):
                _sync(device)
                t = time.perf_counter()
                fn()
                _sync(device)
                times.append(time.perf_counter() - t)
        results += [1000 * statistics.median(times), peak.value]
    model.zero_grad(set_to_none=True)
    return results


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="small@320,paper@640,paper@1216", help="PRESET@SIZE,...")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--dtypes", default="fp32,bf16")
    parser.add_argument("--memory-format", choices=("channels_last", "contiguous"), default="channels_last")
    parser.add_argument("--repeats", type=int, help="timed repeats (default: 5 / 2 / 1 by size)")
    args = parser.parse_args(argv)

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cpu":
        _release_freed_memory_to_os()
    name = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    memory = "cuda.max_memory_allocated" if device.type == "cuda" else "RSS high-water growth (VmHWM)"
    print(f"# torch {torch.__version__} on {name}; batch {args.batch}; {args.memory_format}; peak memory: {memory}")
    print(f"{'case':<12} {'params':>7} {'dtype':<5} {'fwd ms':>9} {'fwd MiB':>8} {'fwd+bwd ms':>11} {'f+b MiB':>8}")
    loss_fn = OETRLoss()
    for case in args.cases.split(","):
        preset, size = case.split("@")
        size = int(size)
        torch.manual_seed(0)
        model = OETR(preset).to(device)
        if args.memory_format == "channels_last":
            model = model.to(memory_format=torch.channels_last)
        params = sum(p.numel() for p in model.parameters()) / 1e6
        for dtype in args.dtypes.split(","):
            repeats = args.repeats or REPEATS.get(size, 2)
            fwd, fwd_mib, step, step_mib = measure(
                model, loss_fn, size, args.batch, dtype, device, args.memory_format == "channels_last", repeats
            )
            mib = [f"{v:8.0f}" if v is not None else f"{'n/a':>8}" for v in (fwd_mib, step_mib)]
            print(f"{case:<12} {params:6.1f}M {dtype:<5} {fwd:9.1f} {mib[0]} {step:11.1f} {mib[1]}", flush=True)


if __name__ == "__main__":
    main()
