# tulip_tiny on a small simulated KITTI-like data set (CPU, minutes); same data and recipe as flash_tiny_sim.yaml.
#   flashsr train --config configs/tulip_tiny_sim.yaml
# The first run simulates the data set into data.root (data.simulate: HDL-64E beams, projected with the TULIP
# convention like real KITTI); later runs reuse it.
model:
  name: tulip_tiny
data:
  root: runs/sim
  simulate: {sensor: hdl64e-kitti, sequences: 10, frames: 12, seed: 0, preset: legacy}
  split: [0.8, 0.1, 0.1]
  sensor: kitti-tulip
  factor: 4
  range_window: [2.0, 80.0]
  augment: {roll: true, flip: true, crop_width: 256}
  batch_size: 8
  workers: 0
  cache: true            # 120 frames of 64 x 1024 fit in memory easily
optim:
  lr: 5.0e-3
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 1
  min_lr: 1.0e-5
train:
  out_dir: runs/tulip_tiny_sim
  epochs: 60
  device: auto
  val_every: 6
  log_every: 4
  val_baseline: bicubic
