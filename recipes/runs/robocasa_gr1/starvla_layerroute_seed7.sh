#!/usr/bin/env bash
# Paper run: RoboCasa-GR1 (24 tasks), starvla_layerroute, seed 7: 100K steps. Settings: paper_run in recipes/launch.sh.
# Data: --dataset.mixture=recipes/mixtures/robocasa_gr1_24.yaml (equal source probability, per-source normalisation).
# Override: DATASET_REPO_ID or DATASET_MIXTURE, DATASET_ROOT (the sources' base directory), OUTPUT_ROOT,
#   RECIPE, WANDB_MODE; extra flags are passed on.
#   --dry-run prints the resolved configuration without launching.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch.sh"
paper_run robocasa_gr1 starvla_layerroute 7 "$@"
