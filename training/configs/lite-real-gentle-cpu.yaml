# lite-real-cpu.yaml, gentler: the shipped `lite` model fine-tuned on the real photo collections (pipelines.yaml
# `real-photos`, depth interpolated from the SfM points), listed once beside the photo-textured synthetic worlds
# (the first 80 scenes of `photos`), at a quarter of the learning rate for 500 steps: lite-real-cpu's 2e-4 lost
# the 7-Scenes stairs (box IoU 0.553 -> 0.428 after its second epoch) while it gained on the held-back photos.
# Measured, not shipped: the same mean box IoU as lite-real-cpu's epoch 2 (0.729 over the 12 real dev sets), and
# boxes that guide almost nothing (the model card, "Selection"). One epoch: the run measured was started with two
# and stopped after the first epoch's checkpoint (the second epoch, after the x0.2 milestone, never ran).
# Zoom crops (one image 2-8x inside the other, boxes recomputed from the depth). Validation: the six held-back
# real scenes. Data as lite-real-cpu.yaml says; then
#   oetr-train fit -c training/configs/lite-real-gentle-cpu.yaml
# Every epoch's checkpoint is kept: the shipped one is chosen on every real dev set (bench/real_sets.py), each on
# its own, not on val_iou alone.
seed_everything: 0
threads: 1                     # torch threads of the training step (loader workers: one each)
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 1
  log_every_n_steps: 25
  gradient_clip_val: 1.0
  default_root_dir: runs/lite-real-gentle-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/lite-real-gentle-cpu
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
  lr: 0.00005
  weight_decay: 0.0001
  warmup_steps: 50
  milestones: [1]
  gamma: 0.2
  panel_every_n_steps: 500
  guided_val_pairs: 0
data:
  shards: [data/shards/real-photos, data/shards/photos80]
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
