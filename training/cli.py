"""``oetr-train``: LightningCLI over :class:`OETRModule` and :class:`ShardDataModule`.

oetr-train fit -c training/configs/tiny-cpu.yaml --data.shards demo/shards
oetr-train validate -c training/configs/tiny-cpu.yaml --ckpt_path runs/tiny/checkpoints/last.ckpt
oetr-train fit --print_config
"""

from __future__ import annotations

import sys

import cv2  # noqa: F401  (imported before anything that may import pycolmap)
from lightning.pytorch.cli import LightningCLI

from training.data import ShardDataModule
from training.module import OETRModule


class OETRTrainCLI(LightningCLI):
    def add_arguments_to_parser(self, parser) -> None:
        # The training stream is re-seeded every epoch (seed, epoch, rank, worker), which needs a
        # fresh loader per epoch; the epoch length is fixed, so every rank runs the same batches.
        parser.set_defaults({"trainer.reload_dataloaders_every_n_epochs": 1})


def main(argv: list[str] | None = None) -> int:
    OETRTrainCLI(
        OETRModule, ShardDataModule, seed_everything_default=0, args=argv, save_config_kwargs={"overwrite": True}
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
