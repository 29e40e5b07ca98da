#!/usr/bin/env bash
# One prepared GPU check of both policies (scripts/gpu_check.py): full size, random weights,
# bf16; latency of the whole sampling (eager / compile_sampling / compile_sampling with CUDA
# graphs, and LeRobot's own pi05: the paper's Table 10 row), one training step at the memory
# planner's largest micro-batch; one JSON file.
#
#   scripts/gpu_check.sh [--device cuda|cpu] [--preset full|tiny] [--out outputs/gpu_check.json]
#                        [--warmup 50 --iters 100] [--budget-s 440] [--phases pi05:eager,...]
#   scripts/gpu_check.sh --device cpu --preset tiny          # CI form, about a minute
#
# The check stops its phases by itself within --budget-s (440 s), rewriting the JSON after
# every phase; this wrapper also ends it with SIGTERM after GPU_CHECK_LIMIT_S (470 s), which
# it answers by writing what it has (exit 124): 8 minutes at most in all.
# Environment: PYTHON (default: the repository's .venv/bin/python, else python).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x "$repo/.venv/bin/python" ]]; then PYTHON="$repo/.venv/bin/python"; else PYTHON=python; fi
fi
export HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}" HF_DATASETS_OFFLINE="${HF_DATASETS_OFFLINE:-1}"
export PYTHONPATH="$repo${PYTHONPATH:+:$PYTHONPATH}"
exec timeout --signal=TERM --kill-after=10 "${GPU_CHECK_LIMIT_S:-470}" \
  "$PYTHON" "$repo/scripts/gpu_check.py" "$@"
