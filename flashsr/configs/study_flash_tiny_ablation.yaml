# The paper's FA/MSF ablation (Table IV) at CPU scale: flash_tiny and its three ablations, three seeds each,
# scored on a fresh simulated set (a seed the training data never used) next to bicubic.
#   flashsr study configs/study_flash_tiny_ablation.yaml --out runs/study_ablation       (~35 min on 2 cores)
# Results of a run are in benchmarks/README.md ("Tiny-scale ablation").
base: flash_tiny_sim.yaml
variants:
  flash: {}
  msf_only: {model.kwargs.fa: false}
  fa_only: {model.kwargs.msf: false}
  none: {model.kwargs.fa: false, model.kwargs.msf: false}
seeds: [0, 1, 2]
compare: [bicubic]
simulate: {sensor: hdl64e-kitti, sequences: 4, frames: 8, seed: 2026}
protocol: tulip
