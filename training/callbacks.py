"""Callbacks that make a distributed run inspectable."""

from __future__ import annotations

import json
from pathlib import Path

import lightning.pytorch as pl


class RankSummary(pl.Callback):
    """Writes ``rank<r>.json`` (global step, training batches and samples seen by that rank) into
    the run folder when fitting ends, so a DDP run's balance across ranks can be checked."""

    def __init__(self) -> None:
        self.batches = 0
        self.samples = 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.batches += 1
        self.samples += int(batch["image0"].shape[0])

    def on_fit_end(self, trainer, pl_module) -> None:
        folder = Path(trainer.log_dir or trainer.default_root_dir)
        folder.mkdir(parents=True, exist_ok=True)
        summary = {
            "rank": trainer.global_rank,
            "world_size": trainer.world_size,
            "global_step": trainer.global_step,
            "train_batches": self.batches,
            "train_samples": self.samples,
        }
        (folder / f"rank{trainer.global_rank}.json").write_text(json.dumps(summary))
