#!/usr/bin/env bash
# The prepared GPU check (ops/bench/gpu_check.py): smoke on CUDA, tiny bf16 steps, a
# paper-width slice (step time, peak memory, MFU) and async planning latency, as one
# table. About 8 minutes on one GPU. `--dry-run` exercises it on the CPU at tiny sizes.
set -euo pipefail
cd "$(dirname "$0")/../.."
# Set up only what is missing: a prepared machine may have no network for pip.
.venv/bin/python -c "import torch, pipeline.cli, stages.bench_latency" 2>/dev/null || bash ops/setup.sh >/dev/null
exec timeout 480 .venv/bin/python -m ops.bench.gpu_check "$@"
