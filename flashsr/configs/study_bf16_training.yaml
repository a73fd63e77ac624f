# Issue 13, point 2: does bf16 autocast training (train.amp: bf16) change what flash_tiny learns? flash_tiny_sim
# in float32 and in bf16, three seeds each; the seed-to-seed spread of the float32 runs is the yardstick.
#   flashsr study configs/study_bf16_training.yaml --out runs/study_bf16      (~55 min on 2 cores without bf16 units)
# Steps/s of both: benchmarks/bench_train.py --configs configs/flash_tiny_sim.yaml --workers [--set train.amp=bf16].
# Results of a run are in benchmarks/README.md ("Reduced precision").
base: flash_tiny_sim.yaml
variants:
  fp32: {}
  bf16: {train.amp: bf16}
seeds: [0, 1, 2]
compare: [bilinear_skip]
simulate: {sensor: hdl64e-kitti, sequences: 4, frames: 8, seed: 2026}
protocol: tulip
