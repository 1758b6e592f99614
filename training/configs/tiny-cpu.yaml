# A few minutes on 2 CPU cores: the small network on small inputs. `make demo` runs it.
#   oetr-train fit -c training/configs/tiny-cpu.yaml --data.shards demo/shards
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 6
  log_every_n_steps: 10
  gradient_clip_val: 1.0
  default_root_dir: runs/tiny-cpu
  enable_progress_bar: true
  logger:
    class_path: lightning.pytorch.loggers.CSVLogger
    init_args:
      save_dir: runs/tiny-cpu
      name: logs
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val_iou
        mode: max
        save_last: true
        filename: "epoch{epoch:02d}-iou{val_iou:.3f}"
        auto_insert_metric_name: false
model:
  model: small
  lr: 0.0005
  weight_decay: 0.0001
  milestones: [5]
  gamma: 0.2
  panel_every_n_steps: 100
data:
  shards: demo/shards
  batch_size: 8
  resize: 256
  pad_to: 256
  epoch_samples: 800
  num_workers: 2
  seed: 0
