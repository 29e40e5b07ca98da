#!/usr/bin/env bash
# Paper run: SimplerEnv (Bridge + RT-1/Fractal), pi05_layerroute, seed 41: 40K steps. Settings: paper_run in recipes/launch.sh.
# Data: --dataset.mixture=recipes/mixtures/simplerenv_bridge_rt1.yaml (equal source probability, per-source normalisation).
# Override: DATASET_REPO_ID or DATASET_MIXTURE, DATASET_ROOT (the sources' base directory), OUTPUT_ROOT,
#   RECIPE, WANDB_MODE; extra flags are passed on.
#   --dry-run prints the resolved configuration without launching.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/../../launch.sh"
paper_run simplerenv pi05_layerroute 41 "$@"
