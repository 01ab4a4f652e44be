#!/usr/bin/env bash
# The one short GPU check for a lent device machine (see bench/README.md, "GPU"): the hardware, TopicFM-fast
# fp32 / fp16 at 1472 px (random published-width weights scaled so they really match; match counts printed),
# and SIFT descriptor matching on CUDA against the CPU searches (times and equality). About 3-5 minutes.
# Writes its tables to $OUT (or ./gpu-check-out). Needs torch with CUDA, numpy, opencv, pyyaml, safetensors.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-gpu-check-out}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
{
  nvidia-smi --query-gpu=name,compute_cap,memory.total,driver_version --format=csv
  lscpu | grep -E "^Model name|^CPU\(s\)"
  lscpu | grep -o -w -E "amx_bf16|avx512_bf16|avx512f|avx2" | sort -u | tr '\n' ' '; echo
  python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
} 2>&1 | tee "$OUT/hardware.txt"
python bench/bench_topicfm.py --variants fast --sizes 1472x1104 --modes after fp16 --devices cuda cpu --runs 3 \
  2>"$OUT/topicfm.log" | tee "$OUT/topicfm.md"
python bench/bench_sift.py --sizes 4000 8000 --threads 2 --repeats 3 2>"$OUT/sift.log" | tee "$OUT/sift.md"
