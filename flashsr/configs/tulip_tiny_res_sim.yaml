# tulip_tiny (~0.19 M parameters) as a residual on hole-skipping linear interpolation in metres
# (model.kwargs.residual: bilinear_skip, started as that interpolation exactly), on 2,000 simulated HDL-64E
# frames (100 sequences x 20, split by sequence). CPU minutes.
#   flashsr train --config tulip_tiny_res_sim
model:
  name: tulip_tiny
  kwargs: {residual: bilinear_skip}
data:
  root: runs/sim2k
  simulate: {sensor: hdl64e-kitti, sequences: 100, frames: 20, seed: 0, preset: legacy}
  split: [0.9, 0.05, 0.05]
  sensor: kitti-tulip
  factor: 4
  range_window: [2.0, 80.0]
  augment: {roll: true, flip: true, crop_width: 256}
  batch_size: 8
  workers: 0
  val_frames: 40
  cache: true            # 2,000 frames of 64 x 1024 float32 are 0.5 GB
optim:
  lr: 2.0e-3
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 1
  min_lr: 1.0e-5
train:
  out_dir: runs/tulip_tiny_res_sim
  epochs: 8
  device: auto
  val_every: 1
  log_every: 20
  val_baseline: bilinear_skip
