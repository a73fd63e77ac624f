# SwinIR-M adapted to range images (SPEC 3.4) on KITTI. The TULIP paper retrained SwinIR without publishing its
# recipe, so this uses TULIP's: AdamW 5e-4, betas (0.9, 0.95), wd 0.01, batch 32, 600 epochs, 60 warm-up epochs
# then half cosine to 0, AMP, L1 on log1p(r/80).
#   flashsr train --config configs/swinir_kitti.yaml data.root=/path/to/kitti
# data.root: a KITTI raw or odometry folder (split by drive), or give data.train_list/data.val_list (flashsr split).
model:
  name: swinir_range
data:
  root: /path/to/kitti   # set this (or pass data.root=... on the command line)
  sensor: kitti-tulip
  factor: 4
  range_window: null
  augment: {roll: false, flip: false, crop_width: null}
  batch_size: 32         # per process
  workers: 8
optim:
  lr: 5.0e-4
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 60
train:
  out_dir: runs/swinir_kitti
  epochs: 600
  amp: bf16
  loss: l1_log
  val_every: 10
  keep_last_n: 2
  log_every: 50
