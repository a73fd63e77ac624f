# LiDAR-SR (Shan et al. 2020, SPEC 3.3) on KITTI: ranges 2-80 m divided by 100 (data.encoding: linear), Gaussian
# noise of 0.03 m on the measured input pixels, L1, Adam 1e-4 (= AdamW without weight decay), batch 32.
# Differences from the paper: the L1 is taken in metres (l1_m), i.e. the paper's L1 on r/100 times 100, which Adam
# does not see (its steps are scale-free); the paper gives no epoch count, so this uses TULIP's 600.
#   flashsr train --config configs/lidarsr_kitti.yaml data.root=/path/to/kitti
# data.root: a KITTI raw or odometry folder (split by drive), or give data.train_list/data.val_list (flashsr split).
model:
  name: lidarsr
data:
  root: /path/to/kitti   # set this (or pass data.root=... on the command line)
  sensor: kitti-tulip
  factor: 4
  range_window: [2.0, 80.0]
  augment: {roll: false, flip: false, crop_width: null, input_noise_m: 0.03}
  encoding: linear       # network space r / 100, as LiDAR-SR
  batch_size: 32         # per process
  workers: 8
optim:
  lr: 1.0e-4
  betas: [0.9, 0.999]
  weight_decay: 0.0
schedule:
  name: constant
  warmup_epochs: 0
train:
  out_dir: runs/lidarsr_kitti
  epochs: 600
  amp: bf16
  loss: l1_m
  val_every: 10
  keep_last_n: 2
  log_every: 50
