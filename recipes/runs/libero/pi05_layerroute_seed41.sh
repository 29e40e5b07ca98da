#!/usr/bin/env bash
# Paper run: LIBERO (4 suites, 1,693 trajectories), pi05_layerroute, seed 41: 30K steps. Settings: paper_run in recipes/launch.sh.
# Override: DATASET_REPO_ID, DATASET_ROOT, OUTPUT_ROOT, RECIPE, WANDB_MODE; extra flags are passed on.
#   --dry-run prints the resolved configuration without launching.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch.sh"
paper_run libero pi05_layerroute 41 "$@"
