"""``oetr-train``: LightningCLI over :class:`OETRModule` and :class:`ShardDataModule`.

oetr-train fit -c training/configs/tiny-cpu.yaml --data.shards demo/shards
oetr-train validate -c training/configs/tiny-cpu.yaml --ckpt_path runs/tiny/checkpoints/last.ckpt
oetr-train fit --print_config
oetr-train fit -c training/configs/tiny-cpu.yaml --threads 2    # torch threads of the training process

Shards that yield nothing usable, a ``--ckpt_path`` that is not a checkpoint, and ``--model.init_weights`` that
are no checkpoint or hold another network than ``--model.model`` end in one line ``error: ...`` and exit status 2.
"""

from __future__ import annotations

import os
import sys
from datetime import timedelta
from pathlib import Path

import cv2  # noqa: F401  (imported before anything that may import pycolmap)
import torch
import torch.distributed as dist
from jsonargparse.typing import PositiveInt
from lightning.pytorch.cli import LightningCLI

from oetr.data.shard_samples import ShardReadError
from oetr.data.shard_specs import ShardSpecError
from oetr.model.checkpoint import CheckpointError, read_checkpoint
from training.data import ShardDataModule
from training.module import InitWeightsError, OETRModule

# --ckpt_path values Lightning resolves itself to a checkpoint of the run (and "registry:NAME", of its registry)
LIGHTNING_CKPT_NAMES = ("last", "best", "hpc")


class OETRTrainCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        # The training stream is re-seeded every epoch (seed, epoch, rank, worker), which needs a
        # fresh loader per epoch; the epoch length is fixed, so every rank runs the same batches.
        parser.set_defaults({"trainer.reload_dataloaders_every_n_epochs": 1})
        parser.add_argument(
            "--threads",
            type=PositiveInt | None,
            default=None,
            help="torch intra-op threads of each training process (default: torch's, one per core; under DDP "
            "Lightning's, cores / processes); loader workers run one each",
        )

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        # Before LightningCLI reads the checkpoint's hyperparameters with a torch.load that raises what it meets.
        if self.config.get("subcommand"):
            check_ckpt_path(self.config[self.config.subcommand].get("ckpt_path"))

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        use_threads(config.get("threads"))


def use_threads(threads: int | None) -> None:
    """Run this process's torch ops on ``threads`` intra-op threads (``None``: leave torch's setting).

    On a CPU whose cores other processes also use, more threads than free cores wait for each other at
    every op: beside two busy processes the demo's training ran 4x slower on two threads than on one
    (``bench/train.py`` measures it). ``OMP_NUM_THREADS``
    is set too, so that Lightning's DDP launchers, which set their own count only where it is unset,
    keep this one in every rank. Loader workers are not affected: PyTorch runs each on one thread.
    """
    if threads is None:
        return
    torch.set_num_threads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)


def check_ckpt_path(ckpt_path: str | Path | None) -> None:
    """Refuse a ``--ckpt_path`` file that is not an OETR checkpoint (missing, empty, cut short, garbage, or
    holding more than tensors and plain data: no pickled code runs) before anything is built.

    Checked with :func:`oetr.model.checkpoint.read_checkpoint` (the whole file is read, and read again by
    Lightning); the names Lightning resolves itself (:data:`LIGHTNING_CKPT_NAMES`, ``registry:...``) and
    URLs are left to it.

    Raises:
        oetr.model.checkpoint.CheckpointError: what is wrong, naming the file.
    """
    if not ckpt_path:
        return
    text = str(ckpt_path)
    if text in LIGHTNING_CKPT_NAMES or text.lower().partition(":")[0] == "registry" or "://" in text:
        return
    read_checkpoint(ckpt_path)


def close_distributed() -> None:
    """Waits for every rank, then destroys the process group.

    Lightning destroys only NCCL groups at exit; a gloo group left to interpreter shutdown is torn
    down in no particular order and now and then aborts the process ("terminate called without an
    active exception", exit code -6; pytorch/pytorch#190489) after a successful fit. The barrier also
    means that whatever a rank wrote at the end of the run is on disk when rank 0 returns; under gloo
    it is a monitored barrier, which names a rank that never arrives instead of waiting for the
    process group's timeout (30 min).
    """
    if dist.is_available() and dist.is_initialized():
        if dist.get_backend() == "gloo":
            dist.monitored_barrier(timeout=timedelta(minutes=5))
        else:
            dist.barrier()
        dist.destroy_process_group()


def _one_line(error: Exception) -> str:
    """The message of a shard or checkpoint error, also when a loader worker re-raised it (the worker's
    traceback text then precedes it)."""
    text = str(error).strip().splitlines()[-1] if str(error).strip() else type(error).__name__
    return text.split(f"{type(error).__name__}: ", 1)[-1]


def main(argv: list[str] | None = None) -> int:
    try:
        OETRTrainCLI(
            OETRModule, ShardDataModule, seed_everything_default=0, args=argv, save_config_kwargs={"overwrite": True}
        )
    # Shards naming or yielding nothing usable, checkpoints (--ckpt_path, --model.init_weights) that cannot be used
    except (ShardSpecError, ShardReadError, CheckpointError, InitWeightsError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    close_distributed()
    return 0


if __name__ == "__main__":
    sys.exit(main())
