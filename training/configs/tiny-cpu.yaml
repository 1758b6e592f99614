# Minutes on 2 CPU cores: the small network, 256 px inputs, ~800 steps. `make demo` runs it.
#   oetr-train fit -c training/configs/tiny-cpu.yaml --data.shards demo/shards
seed_everything: 0
# One torch thread for the step, one loader worker beside it. torch's default (a thread per core) is faster
# on an idle machine, but its threads wait for each other whenever anything else runs: on 2 cores 1.57 vs
# 2.06 steps/s quiet, 0.93 vs 0.23 with two processes spinning beside it (README, "Training"; bench/train.py).
# --threads N sets another count; null: torch's default.
threads: 1
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true          # bf16 autocast is slower than fp32 for the small network on CPU
  max_epochs: 4
  log_every_n_steps: 20
  gradient_clip_val: 1.0
  default_root_dir: runs/tiny-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/tiny-cpu
      name: ""
      version: ""
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_iou
        mode: max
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
  model: small
  lr: 0.001
  weight_decay: 0.0001
  warmup_steps: 50
  milestones: [3]
  gamma: 0.3
  panel_every_n_steps: 200
  guided_val_pairs: 16
data:
  shards: demo/shards
  batch_size: 8
  resize: 256
  pad_to: 256
  epoch_samples: 1600         # 200 steps an epoch
  num_workers: 1
  seed: 0
  augmentation:
    crop_prob: 0.0            # crops pay off with more data and steps than a demo has
    photometric_prob: 0.5
    flip_prob: 0.5
    swap_prob: 0.5
