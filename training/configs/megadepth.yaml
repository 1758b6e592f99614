# The paper's setup: MegaDepth shards (IMC2021 scenes excluded), the paper network with ImageNet
# ResNet-50 weights, 1200 px long side padded to 1216, batch 8, AdamW 1e-4 / 1e-4, 35 epochs,
# bf16, DDP over every GPU of every node (set trainer.num_nodes for several nodes).
#   oetr-train fit -c training/configs/megadepth.yaml --data.shards data/shards/megadepth \
#       --model.backbone_weights ~/.cache/torch/hub/checkpoints/resnet50-0676ba61.pth
seed_everything: 0
trainer:
  accelerator: gpu
  devices: -1
  num_nodes: 1
  strategy: ddp
  precision: bf16-mixed
  max_epochs: 35
  gradient_clip_val: 0.1
  log_every_n_steps: 50
  sync_batchnorm: false      # the paper backbone's BatchNorm is frozen
  default_root_dir: runs/megadepth
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: runs/megadepth
      name: tb
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_iou
        mode: max
        save_top_k: 3
        filename: "epoch{epoch:02d}-iou{val_iou:.3f}"
        auto_insert_metric_name: false
    # last.ckpt: the latest weights, rewritten after every validation (for resuming). Lightning's
    # save_last only follows the best-IoU saves, so after a validation that does not improve it is stale.
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
        save_top_k: 1
        enable_version_counter: false
model:
  model: paper
  backbone_weights: hub       # torch hub's cache file; or a path to resnet50 ImageNet weights
  lr: 0.0001
  weight_decay: 0.0001
  milestones: [25, 32]
  gamma: 0.1
  warmup_steps: 1000
  panel_every_n_steps: 1000
data:
  shards: data/shards/megadepth
  batch_size: 4               # per GPU: 2 GPUs x 4 = the paper's batch of 8
  resize: 1200
  pad_to: 1216
  num_workers: 8
  seed: 0
  augmentation:
    crop_prob: 0.5            # crops change the overlap scale; both boxes recomputed from depth
    photometric_prob: 0.8
    flip_prob: 0.5
    swap_prob: 0.5
