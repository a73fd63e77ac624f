# tulip_tiny (~0.19 M parameters) for the Ouster OS1-64 (`os1-64-1024`: beam table of ouster_example.json), 16 -> 64 rows,
# as a residual on hole-skipping linear interpolation in metres (started as that interpolation exactly),
# correcting only pixels across jumps of more than 10 % or next to an empty neighbour (residual_gate), each output
# kept between its two measured neighbours (residual_clamp). 480 simulated frames of this sensor (24 street
# sequences x 20, legacy simulator), a 2-core CPU. Scores on real scans: benchmarks/README.md ("Other sensors").
#   flashsr train --config tulip_tiny_res_os1-64
model:
  name: tulip_tiny
  kwargs: {residual: bilinear_skip, residual_gate: 0.1, residual_clamp: true}
data:
  root: runs/sim_os1-64
  simulate: {sensor: os1-64-1024, sequences: 24, frames: 20, seed: 0, preset: legacy}
  split: [0.9, 0.05, 0.05]
  sensor: os1-64-1024
  factor: 4
  range_window: [2.0, 80.0]
  augment: {roll: true, flip: true, crop_width: 256}
  batch_size: 8
  workers: 0
  val_frames: 24
  cache: memory
optim:
  lr: 2.0e-3
  betas: [0.9, 0.95]
  weight_decay: 0.01
schedule:
  name: tulip
  warmup_epochs: 1
  min_lr: 1.0e-5
train:
  out_dir: runs/tulip_tiny_res_os1-64
  epochs: 12
  device: auto
  val_every: 3
  log_every: 20
  val_baseline: bilinear_skip
