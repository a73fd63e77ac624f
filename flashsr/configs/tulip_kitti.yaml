# TULIP-base on KITTI at the official settings (SPEC 3.1): AdamW 5e-4, betas (0.9, 0.95), wd 0.01 (none on
# biases/norms), effective batch 32, 600 epochs, 60 warm-up epochs then half cosine to 0, AMP, L1 on log1p(r/80)
# over all pixels, no gradient clipping.
#   flashsr train --config configs/tulip_kitti.yaml data.root=/path/to/kitti
#   torchrun --nproc_per_node=4 -m flashsr.cli train --config configs/tulip_kitti.yaml data.root=... data.batch_size=8
# data.root: a KITTI raw (<date>/<drive>_sync/velodyne_points/data/*.bin) or odometry (sequences/NN/velodyne/*.bin)
# folder, split by drive with data.split/data.split_seed; or give data.train_list/data.val_list (flashsr split).
model:
  name: tulip
data:
  root: /path/to/kitti   # set this (or pass data.root=... on the command line)
  sensor: kitti-tulip
  factor: 4
  range_window: null     # TULIP trains on every return (projection drops > 120 m)
  augment: {roll: false, flip: false, crop_width: null}
  batch_size: 32         # per process: 32 on one GPU, 32/N under torchrun with N GPUs
  workers: 8
optim:
  lr: 5.0e-4
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 60
  min_lr: 0.0
train:
  out_dir: runs/tulip_kitti
  epochs: 600
  amp: bf16              # the official code autocasts to fp16; bf16 needs no GradScaler on Ampere and newer
  loss: l1_log
  mask_empty: false
  grad_clip: null
  val_every: 10
  keep_last_n: 2
  log_every: 50
