# tulip_tiny (~0.19 M parameters) as a residual on hole-skipping linear interpolation in metres, with the gate and
# the clamp of the shipped flash_small trained in (residual_gate: only pixels between measured rows that jump by
# more than 10 % or have an empty neighbour are corrected; residual_clamp: each output stays between its two
# measured neighbours). The default shipped KITTI model (real time on 2 CPU cores): tulip_tiny_res_sim's schedule,
# on 2,000 frames of the current simulator (runs/sim2k_v2 in benchmarks/README.md; 12 min to simulate), 6 min of
# training on the quiet 2-core VM.
# The run that made flashsr/weights/tulip_tiny_res_gate_sim.safetensors (benchmarks/README.md, "Quality").
#   flashsr train --config tulip_tiny_res_gate_sim
model:
  name: tulip_tiny
  kwargs: {residual: bilinear_skip, residual_gate: 0.1, residual_clamp: true}
data:
  root: runs/sim2k_v2
  simulate: {sensor: hdl64e-kitti, sequences: 100, frames: 20, seed: 0}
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
  out_dir: runs/tulip_tiny_res_gate_sim
  epochs: 8
  device: auto
  val_every: 1
  log_every: 20
  val_baseline: bilinear_skip
