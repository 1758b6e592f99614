# A second stage tried for the shipped `lite` model (lite-cpu.yaml) and not shipped: it learnt its own data
# and lost on the held-out sets (oetr/weights/MODEL_CARD.md, "Tried for the hard cases"). Fine-tuning on the
# hard cases of pipelines.yaml `photos-hard` (one view inside the other at zoom 3-10, tilts up to 75 degrees,
# night, thermal-like and low-texture views), at a fifth of the first stage's learning rate:
#   datagen synth --pipeline photos-hard --workers 2 && datagen build --pipeline photos-hard --workers 2
#   oetr-train fit -c training/configs/lite-hard-cpu.yaml
# --model.init_weights=shipped starts from the first stage as it ships (oetr/weights/oetr-lite.pt).
seed_everything: 0
threads: 1                     # torch threads of the training step (loader workers: one each)
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 3
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  default_root_dir: runs/lite-hard-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/lite-hard-cpu
      name: ""
      version: ""
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_iou
        mode: max
        filename: "epoch{epoch:02d}-iou{val_iou:.3f}"
        auto_insert_metric_name: false
    # last.ckpt: the latest weights, rewritten after every validation (resume from it).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
        save_top_k: 1
        enable_version_counter: false
model:
  model: lite
  backbone_weights: pretrained
  init_weights: runs/lite-cpu/checkpoints/last.ckpt   # the first stage (its export is oetr/weights/oetr-lite.pt)
  lr: 0.0001
  weight_decay: 0.0001
  warmup_steps: 100
  milestones: [2]
  gamma: 0.2
  panel_every_n_steps: 500
  guided_val_pairs: 0
data:
  shards: data/shards/photos-hard
  batch_size: 12
  resize: 384
  pad_to: 384
  epoch_samples: 7200          # 600 steps an epoch
  num_workers: 2
  evidence: true               # SIFT evidence computed in the loader workers, beside the training step
  seed: 0
  augmentation:
    crop_prob: 0.3             # crops change overlaps and scale ratios; both boxes recomputed from depth
    photometric_prob: 0.5
    flip_prob: 0.5
    swap_prob: 0.5
