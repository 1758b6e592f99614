# The shipped `lite` model fine-tuned on real photographs: the photo collections reconstructed by the toolkit
# itself (pipelines.yaml `real-photos`: `datagen reconstruct`, then `datagen build` with depth interpolated from
# the SfM points), listed twice, mixed with photo-textured synthetic worlds (the first 80 scenes of `photos`, so
# that what the renders taught is kept); zoom crops (one image cut 2-8x inside its overlap, boxes recomputed from
# the depth) give real pairs with large scale changes. Validation: the six held-back real scenes.
#   datagen reconstruct --pipeline real-photos && datagen build --pipeline real-photos --workers 2
#   datagen synth --pipeline photos --scenes 80 --out data/photos80 --workers 2
#   datagen build --pipeline photos --root data/photos80 --out data/shards/photos80 --val-scenes synth079 --workers 2
#   oetr-train fit -c training/configs/lite-real-cpu.yaml
# Every epoch's checkpoint is kept: the shipped one is chosen on every real dev set (bench/real_sets.py), each on
# its own, not on val_iou alone.
seed_everything: 0
threads: 1                     # torch threads of the training step (loader workers: one each)
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 3
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  default_root_dir: runs/lite-real-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/lite-real-cpu
      name: ""
      version: ""
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_iou
        mode: max
        filename: "epoch{epoch:02d}-iou{val_iou:.3f}"
        save_top_k: -1         # every epoch's: chosen afterwards on the real dev sets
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
  init_weights: shipped        # oetr/weights/oetr-lite.pt, trained on the `photos` renders (its model card)
  lr: 0.0002
  weight_decay: 0.0001
  warmup_steps: 100
  milestones: [2]
  gamma: 0.2
  panel_every_n_steps: 500
  guided_val_pairs: 0
data:
  shards: [data/shards/real-photos, data/shards/real-photos, data/shards/photos80]
  val_shards: data/shards/real-photos
  batch_size: 12
  resize: 384
  pad_to: 384
  epoch_samples: 6000          # 500 steps an epoch
  num_workers: 2
  evidence: true               # SIFT evidence computed in the loader workers, beside the training step
  seed: 0
  augmentation:
    crop_prob: 0.3             # crops change overlaps and scale ratios; both boxes recomputed from depth
    zoom_prob: 0.25            # one image 2-8x inside the other (training/augment.py zoom_crop)
    photometric_prob: 0.5
    flip_prob: 0.5
    swap_prob: 0.5
