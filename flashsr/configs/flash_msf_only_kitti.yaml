# FLASH ablation (SPEC 3.2, paper table): MSF skips, plain window attention.
# Same settings as flash_kitti.yaml (the paper's): AdamW 5e-4, betas (0.9, 0.999), wd 0.01, batch 8 on each
# of two GPUs, warm-up 60 then cosine restarts every 600 epochs at 0.7x the peak, AMP, 2-80 m window.
#   flashsr train --config configs/flash_msf_only_kitti.yaml data.root=/path/to/kitti data.batch_size=16
#   torchrun --nproc_per_node=2 -m flashsr.cli train --config configs/flash_msf_only_kitti.yaml data.root=/path/to/kitti
# data.root: a KITTI raw or odometry folder (split by drive), or give data.train_list/data.val_list (flashsr split).
model:
  name: flash_msf_only
data:
  root: /path/to/kitti   # set this (or pass data.root=... on the command line)
  sensor: kitti-tulip
  factor: 4
  range_window: [2.0, 80.0]
  augment: {roll: false, flip: false, crop_width: null}
  batch_size: 8          # per process (paper: 8 on each of 2 GPUs)
  workers: 8
optim:
  lr: 5.0e-4
  betas: [0.9, 0.999]
  weight_decay: 0.01
schedule:
  name: flash_paper
  warmup_epochs: 60
  restart_epochs: 600
  restart_decay: 0.7
  min_lr: 0.0
train:
  out_dir: runs/flash_msf_only_kitti
  epochs: 600
  amp: bf16              # the official code autocasts to fp16 (train.amp=fp16 uses a GradScaler)
  loss: l1_log
  mask_empty: false
  grad_clip: null
  val_every: 10
  keep_last_n: 2
  log_every: 50
