"""The LightningModule: OETR, its loss (paper Eq. 4), AdamW with a step schedule, box metrics.

Validation metrics, over both images of every valid pair (``oetr.geometry.boxes`` conventions):

* ``val/iou``: mean IoU of predicted and ground-truth boxes;
* ``val/recall@t``: share of boxes with IoU >= t, for t = 0.5, 0.75, 0.9;
* ``val/oiou``: overall IoU, total intersection area / total union area (large boxes weigh more);
* ``val/iou_whole``: the same mean IoU for the trivial prediction "the whole image", the baseline
  a trained model must beat;
* ``val/auc@{5,10,20}_{plain,guided}`` (with ``guided_val_pairs``): relative-pose AUC of SIFT
  matching on the first validation pairs, plain and guided by the predicted boxes
  (:func:`oetr.guidance.guide.guide_pair`, :func:`oetr.eval.metrics.evaluate_pair`): what the boxes buy.

Image panels (pairs with ground truth in green, predictions in red) go to TensorBoard when the
logger has ``add_image``, and to PNG files under the log folder otherwise.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import torch
from torchmetrics import MeanMetric, SumMetric

from oetr.eval.metrics import AUC_THRESHOLDS, evaluate_pair, pose_auc
from oetr.geometry.boxes import RECALL_THRESHOLDS, box_area, box_iou, intersection
from oetr.geometry.cameras import Camera, PairGeometry, Pose
from oetr.guidance.guide import guide_pair
from oetr.guidance.modes import MODEL, NONE
from oetr.guidance.settings import GuidanceSettings
from oetr.matchers import make_matcher
from oetr.model import OETR
from oetr.model.checkpoint import SHIPPED_WEIGHTS
from oetr.model.config import PRESETS, OETRConfig
from oetr.model.losses import LossWeights, OETRLoss
from oetr.utils.drawing import draw_box, fit_height

logger = logging.getLogger("training")
# The pair as the network saw it, natively; predicted boxes always guide, widened as `oetr evaluate` does.
GUIDED_VALIDATION = GuidanceSettings(long_side=None, check=None)


def _recall_key(threshold: float) -> str:
    return f"recall{round(threshold * 100)}"  # module names cannot hold dots


class InitWeightsError(ValueError):
    """``init_weights`` that hold another network than ``model`` names; the message names the file."""


def _network(conf: OETRConfig) -> OETRConfig:
    """``conf`` but its inference long side, which no weight depends on (a training checkpoint holds the size
    it was trained at): the network itself."""
    return dataclasses.replace(conf, long_side=OETRConfig.long_side)


def _network_name(conf: OETRConfig) -> str:
    """``"the 'lite' network"`` for the network of a preset, ``"another network"`` for one of its own."""
    presets = (name for name, preset in PRESETS.items() if _network(preset) == _network(conf))
    return next((f"the {name!r} network" for name in presets), "another network")


class OETRModule(pl.LightningModule):
    """Trains :class:`oetr.model.OETR`.

    Args:
        model: a preset name (``"paper"``, ``"small"``, ``"lite"``) or an ``OETRConfig`` dict.
        backbone_weights: pretrained backbone weights: a file, or ``"pretrained"`` for where they are
            found offline (torch hub's cache for ResNet-50, ``"hub"`` is the same; the wheels for XFeat
            and EfficientNet-Lite0), or ``None`` for none (a backbone trained from scratch).
        lr, weight_decay: AdamW (paper: 1e-4 and 1e-4).
        milestones, gamma: the learning rate is multiplied by ``gamma`` at each of these epochs.
        warmup_steps: linear learning-rate warm-up over the first steps (0: none).
        loss_weights: ``{"consistency", "center", "giou", "l1"}`` (paper: 1, 1, 0.5, 0.5).
        panel_every_n_steps: log a panel of training pairs every this many steps (0: never).
        panel_pairs: pairs per panel.
        guided_val_pairs: validation pairs matched with SIFT, plain and guided, each validation
            (on rank 0; 0: none).
        init_weights: start from these network weights (fine-tuning): a checkpoint of
            :meth:`OETR.save_checkpoint` or of training, or ``"shipped"`` for the shipped model; its
            network must be the one ``model`` names (its long side may differ). Loaded after
            ``backbone_weights``, replacing them.
    """

    def __init__(
        self,
        model: str | dict = "small",
        backbone_weights: str | None = None,
        lr: float = 1e-4,
        weight_decay: float = 1e-4,
        milestones: list[int] | None = None,
        gamma: float = 0.1,
        loss_weights: dict | None = None,
        warmup_steps: int = 0,
        panel_every_n_steps: int = 500,
        panel_pairs: int = 4,
        guided_val_pairs: int = 0,
        init_weights: str | None = None,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.model = OETR(model)
        if backbone_weights:
            default = backbone_weights in ("hub", "pretrained")
            used = self.model.load_backbone_weights(None if default else backbone_weights)
            logger.info("backbone weights loaded from %s", used)
        if init_weights:
            self._start_from(init_weights)
        self.loss = OETRLoss(LossWeights(**(loss_weights or {})))
        # The network's own input normalisation (ImageNet's; the official network's (x - 0.45) / 0.225).
        self.register_buffer("mean", torch.tensor(self.model.input_mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.model.input_std).view(1, 3, 1, 1), persistent=False)
        self.val_metrics = torch.nn.ModuleDict({
            "loss": MeanMetric(), "iou": MeanMetric(), "iou_whole": MeanMetric(),
            **{_recall_key(t): MeanMetric() for t in RECALL_THRESHOLDS},
            "intersection": SumMetric(), "union": SumMetric(),
        })  # fmt: skip
        self._pose_errors: dict[str, list[float]] = {"plain": [], "guided": []}

    def _start_from(self, weights: str) -> None:
        """Load every network weight of checkpoint ``weights`` (``"shipped"``: the shipped model).

        Raises:
            oetr.model.checkpoint.CheckpointError: a file that is no OETR checkpoint.
            InitWeightsError: a checkpoint of another network than ``model``.
        """
        start = OETR.pretrained() if weights == "shipped" else OETR.from_checkpoint(weights)
        if _network(start.conf) != _network(self.model.conf):
            name = SHIPPED_WEIGHTS if weights == "shipped" else weights
            raise InitWeightsError(
                f"{name}: init_weights hold {_network_name(start.conf)}, not the one of model={self.hparams.model!r}"
            )
        self.model.load_state_dict(start.state_dict())
        logger.info("network weights loaded from %s", weights)

    def _normalize(self, image: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` uint8 RGB -> float, normalised as the network expects."""
        return (image.float() / 255 - self.mean) / self.std

    def forward(self, batch: dict) -> dict:
        return self.model(
            self._normalize(batch["image0"]),
            self._normalize(batch["image1"]),
            batch["mask0"],
            batch["mask1"],
            batch.get("evidence0"),
            batch.get("evidence1"),
        )

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        pred = self(batch)
        losses = self.loss(pred, batch["box0"], batch["box1"], batch["valid"])
        b = batch["image0"].shape[0]
        self.log_dict({f"train/{k}": v for k, v in losses.items()}, prog_bar=False, batch_size=b, sync_dist=True)
        self.log("train/loss", losses["total"], prog_bar=True, batch_size=b, sync_dist=True)
        self.log("train/skipped", batch["skipped"].float(), reduce_fx="sum", batch_size=b, sync_dist=True)
        every = self.hparams.panel_every_n_steps
        if every and self.global_step % every == 0 and self.global_rank == 0:
            self._log_panel(batch, pred, f"train/panel_{self.global_step:07d}")
        return losses["total"]

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        pred = self(batch)
        valid = batch["valid"].bool()
        losses = self.loss(pred, batch["box0"], batch["box1"], valid)
        counted = losses["num_valid"]  # the pairs the loss averaged over (valid, with usable boxes)
        if counted > 0:  # weighted, so placeholders and uneven ranks do not bias the mean
            self.val_metrics["loss"].update(losses["total"].detach(), weight=counted)
        for k in "01":
            gt, box = batch[f"box{k}"][valid], pred[f"box{k}"][valid].float()
            if not len(gt):
                continue
            size = batch[f"size{k}"][valid]
            whole = torch.cat([torch.zeros_like(size), size], dim=1)
            iou = box_iou(box, gt)
            self.val_metrics["iou"].update(iou)
            self.val_metrics["iou_whole"].update(box_iou(whole, gt))
            for t in RECALL_THRESHOLDS:
                self.val_metrics[_recall_key(t)].update((iou >= t).float())
            inter = box_area(intersection(box, gt))
            self.val_metrics["intersection"].update(inter)
            self.val_metrics["union"].update(box_area(box) + box_area(gt) - inter)
        if batch_idx == 0 and self.global_rank == 0:
            self._log_panel(batch, pred, f"val/panel_{self.global_step:07d}")
        if self.global_rank == 0 and len(self._pose_errors["plain"]) < self.hparams.guided_val_pairs:
            self._match_pairs(batch, pred, valid)

    def _match_pairs(self, batch: dict, pred: dict, valid: torch.Tensor) -> None:
        """SIFT on the pair as the network saw it, plain and guided by the predicted boxes."""
        matcher = make_matcher("sift")
        for b in torch.nonzero(valid).flatten().tolist():
            if len(self._pose_errors["plain"]) >= self.hparams.guided_val_pairs:
                return
            images, boxes, cameras = [], [], []
            for k in "01":
                w, h = (int(v) for v in batch[f"size{k}"][b])
                images.append(np.ascontiguousarray(batch[f"image{k}"][b, :, :h, :w].permute(1, 2, 0).cpu().numpy()))
                boxes.append(pred[f"box{k}"][b].detach().float().cpu().numpy())
                cameras.append(Camera(batch[f"K{k}"][b].cpu().numpy(), w, h))
            geometry = PairGeometry(*cameras, Pose(batch["T_0to1"][b].cpu().numpy()))
            predicted = tuple(boxes)
            for name, mode in (("plain", NONE), ("guided", MODEL)):
                m = guide_pair(matcher, *images, mode, lambda p=predicted: p, GUIDED_VALIDATION)[0].matches
                result = evaluate_pair(m.mkpts0, m.mkpts1, geometry, len(m.kpts0), len(m.kpts1))
                self._pose_errors[name].append(result.error_pose)

    def _log_pose_auc(self) -> None:
        for mode, errors in self._pose_errors.items():
            if errors:
                for threshold, auc in zip(AUC_THRESHOLDS, pose_auc(errors), strict=True):
                    self.log(f"val/auc@{threshold:g}_{mode}", auc, rank_zero_only=True)
            errors.clear()

    def on_validation_epoch_end(self) -> None:
        self._log_pose_auc()
        m = self.val_metrics
        # Collective decision: a rank whose share held no valid pair must still join the metric sync.
        if not self.trainer.strategy.reduce_boolean_decision(m["iou"].update_called, all=False):
            return
        values = {f"val/{k}": m[k].compute() for k in ("loss", "iou", "iou_whole")}
        values.update({f"val/recall@{t}": m[_recall_key(t)].compute() for t in RECALL_THRESHOLDS})
        values["val/oiou"] = m["intersection"].compute() / m["union"].compute().clamp_min(1e-9)
        self.log_dict(values, prog_bar=False)
        self.log("val_iou", values["val/iou"], prog_bar=True)  # a slash-free name for checkpoint file names
        for metric in m.values():
            metric.reset()

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self.validation_step(batch, batch_idx)

    def on_test_epoch_end(self) -> None:
        self.on_validation_epoch_end()

    def configure_optimizers(self):
        trainable = [p for p in self.parameters() if p.requires_grad]  # a frozen backbone has none
        optimizer = torch.optim.AdamW(trainable, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, self._lr_factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _lr_factor(self, step: int) -> float:
        """Warm-up (per optimizer step, ``step`` 0-based: LambdaLR's count) times the step schedule (per
        epoch, the trainer's): a function of step and epoch only, so a resumed run continues on the same
        curve, whatever its steps per epoch."""
        warmup = min(1.0, (step + 1) / self.hparams.warmup_steps) if self.hparams.warmup_steps else 1.0
        epoch = self.trainer.current_epoch if self._trainer is not None else 0
        passed = sum(epoch >= m for m in self.hparams.milestones or [])
        return warmup * self.hparams.gamma**passed

    def _apply_epoch_rate(self) -> None:
        """LambdaLR computed the rate of this epoch's first step after the last epoch's last step, while
        the trainer was still in that epoch: recompute it now, so a milestone applies from its epoch's
        first step (and a resumed run starts on the curve)."""
        scheduler = self.lr_schedulers()
        for group, base in zip(self.trainer.optimizers[0].param_groups, scheduler.base_lrs, strict=True):
            group["lr"] = base * self._lr_factor(scheduler.last_epoch)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # What OETR.from_checkpoint needs (it strips the "model." prefix of the state dict). The
        # inference resolution is the one the network was trained at.
        config = self.model.conf.to_dict()
        resize = getattr(getattr(self.trainer, "datamodule", None), "resize", None)
        if resize:
            config["long_side"] = int(resize)
        checkpoint["oetr_config"] = config

    def setup(self, stage: str) -> None:
        # trainer.log_dir is a collective under DDP: read it here, on every rank, not in rank-0-only code.
        self._panel_dir = Path(self.trainer.log_dir or self.trainer.default_root_dir) / "panels"

    def on_train_epoch_start(self) -> None:
        self._apply_epoch_rate()
        self.log("train/lr", self.trainer.optimizers[0].param_groups[0]["lr"], sync_dist=True)

    # ----------------------------------------------------------------------------------------------

    def _log_panel(self, batch: dict, pred: dict, name: str) -> None:
        panel = draw_panel(
            batch, {k: pred[k].detach().float().cpu() for k in ("box0", "box1")}, self.hparams.panel_pairs
        )
        experiment = getattr(self.logger, "experiment", None)
        if experiment is not None and hasattr(experiment, "add_image"):
            experiment.add_image(name, panel, self.global_step, dataformats="HWC")
            return
        self._panel_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(self._panel_dir / f"{name.replace('/', '_')}.png"), panel[..., ::-1])


def draw_panel(batch: dict, pred: dict, pairs: int = 4, height: int = 200) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB: one row per pair, ground truth in green, prediction in red."""
    rows = []
    for b in range(min(pairs, batch["image0"].shape[0])):
        tiles = []
        for k in "01":
            w, h = (int(v) for v in batch[f"size{k}"][b])
            image = np.ascontiguousarray(batch[f"image{k}"][b, :, :h, :w].permute(1, 2, 0).cpu().numpy())
            image, s = fit_height(image, height)
            for box, colour in ((batch[f"box{k}"][b], (0, 255, 0)), (pred[f"box{k}"][b], (255, 0, 0))):
                draw_box(image, box.tolist(), colour, s)
            tiles += [image, np.zeros((height, 4, 3), np.uint8)]
        rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows], axis=0)
