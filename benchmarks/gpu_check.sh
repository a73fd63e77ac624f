#!/usr/bin/env bash
# The one prepared GPU check of issue 7, for a session that is lent a device machine (H100/H200):
#   device run:  bash benchmarks/gpu_check.sh        (timeout_s 540; results come back under $OUT)
# The device image has python3 with a CUDA torch but no registry access, so flashsr runs from the source tree
# (PYTHONPATH) with the packages the image holds; onnxruntime rows are skipped there if it is missing.
set -euo pipefail
OUT=${OUT:-/tmp/gpu_out}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/gpu.txt"
python3 -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())" | tee -a "$OUT/gpu.txt"
# every GPU mode, with the achieved GFLOP/s against this GPU's measured float32 and bfloat16 matmul peak
python3 -m flashsr.cli benchmark --device cuda --models flash,tulip,flash_small --mc-samples 20 \
  --modes eager,compile,graphs,bf16 --repeats 50 --json "$OUT/gpu_benchmark.json" | tee "$OUT/gpu_benchmark.md"
python3 -m pytest -q -p no:cacheprovider tests/test_metrics.py 2>&1 | tail -3 | tee "$OUT/gpu_tests.txt"
