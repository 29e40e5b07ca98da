#!/usr/bin/env bash
# Paper run: SimplerEnv (Bridge + RT-1/Fractal), pi05_layerroute, seed 41: 40K steps. Settings: paper_run in recipes/launch.sh.
# Override: DATASET_REPO_ID, DATASET_ROOT, OUTPUT_ROOT, RECIPE, WANDB_MODE; extra flags are passed on.
#   --dry-run prints the resolved configuration without launching.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch.sh"
paper_run simplerenv pi05_layerroute 41 "$@"
