# flash_small (~3.8 M parameters) as a residual on hole-skipping linear interpolation in metres
# (model.kwargs.residual: bilinear_skip, started as that interpolation exactly), correcting only pixels between
# measured rows that jump by more than 10 % or have an empty neighbour (residual_gate), each output kept between
# its two measured neighbours (residual_clamp); 2,000 simulated HDL-64E frames, a 2-core CPU, about an hour.
# The run that made flashsr/weights/flash_small_res_sim.safetensors (benchmarks/README.md, "Quality").
#   flashsr train --config flash_small_res_sim
model:
  name: flash_small
  kwargs: {residual: bilinear_skip, residual_gate: 0.1, residual_clamp: true}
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
  cache: disk            # projected once into a memory-mapped stack (0.5 GB) that later runs reuse
optim:
  lr: 2.0e-3
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 1
  min_lr: 1.0e-5
train:
  out_dir: runs/flash_small_res_sim
  epochs: 10
  device: auto
  val_every: 1
  log_every: 20
  val_baseline: bilinear_skip
