# The shipped `lite` model, trained on 2 CPU cores in about two hours: frozen pretrained XFeat descriptors
# with SIFT correspondence evidence (computed by the two loader workers beside the training step, which
# runs on one torch thread, `threads: 1`: so the three processes do not wait for each other);
# only the backbone is frozen. Data: photo-textured synthetic worlds (pipelines.yaml `photos`; the
# held-out photos make `photos-heldout`, for evaluation only):
#   datagen synth --pipeline photos --workers 2 && datagen build --pipeline photos --workers 2
#   oetr-train fit -c training/configs/lite-cpu.yaml
# Export for shipping: OETR.from_checkpoint("runs/lite-cpu/checkpoints/last.ckpt").save_checkpoint(PATH)
seed_everything: 0
threads: 1                     # torch threads of the training step (loader workers: one each)
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 5
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  default_root_dir: runs/lite-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/lite-cpu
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
  lr: 0.0005
  weight_decay: 0.0001
  warmup_steps: 200
  milestones: [4]
  gamma: 0.2
  panel_every_n_steps: 500
  guided_val_pairs: 0
data:
  shards: data/shards/photos
  batch_size: 12
  resize: 384
  pad_to: 384
  epoch_samples: 9600          # 800 steps an epoch
  num_workers: 2
  evidence: true               # SIFT evidence computed in the loader workers, beside the training step
  seed: 0
  augmentation:
    crop_prob: 0.3             # crops change overlaps and scale ratios; both boxes recomputed from depth
    photometric_prob: 0.5
    flip_prob: 0.5
    swap_prob: 0.5
