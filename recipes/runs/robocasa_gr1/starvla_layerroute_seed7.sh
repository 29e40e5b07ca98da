#!/usr/bin/env bash
# Paper run: RoboCasa-GR1 (24 tasks), starvla_layerroute, seed 7: 100K steps. Settings: paper_run in recipes/launch.sh.
# Override: DATASET_REPO_ID, DATASET_ROOT, OUTPUT_ROOT, RECIPE, WANDB_MODE; extra flags are passed on.
#   --dry-run prints the resolved configuration without launching.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch.sh"
paper_run robocasa_gr1 starvla_layerroute 7 "$@"
