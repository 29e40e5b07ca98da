#!/usr/bin/env bash
# Paper ablation: Table 7 (routing-policy controls) on LIBERO, starvla_layerroute, seeds 7 / 42 / 41, 30K steps each.
# Settings: ablation_run in recipes/ablations/ablate.sh. Extra flags are passed on (they win):
#   --dry-run prints every command without running anything; --seeds=7 runs one seed.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/ablate.sh"
ablation_run route-controls starvla_layerroute "$@"
