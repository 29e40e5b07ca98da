# SimplerEnv training mixture (paper, App. "Cross-benchmark execution"): "the same LeRobot
# conversions of Bridge and RT-1, with equal source probability and benchmark-specific
# normalization" -> two sources, weight 1 each, each normalised with its own statistics group.
# Used by recipes/runs/simplerenv/*.sh (paper_run in recipes/launch.sh):
#   --dataset.mixture=recipes/mixtures/simplerenv_bridge_rt1.yaml [--dataset.root=DIR]
# With --dataset.root=DIR a source is read from DIR/<repo_id>; without it, from the LeRobot
# cache ($HF_LEROBOT_HOME/<repo_id>) or the Hub.
#
# Statistics groups (issue 21): StarVLA keys statistics by embodiment, and its SimplerEnv
# clients send that key as `unnorm_key`: Bridge is `oxe_bridge` (WidowX), RT-1/Fractal `oxe_rt1`
# (Google Robot). The checkpoint keys its statistics the same way: evaluate one side with
# --policy.norm_source=oxe_bridge / oxe_rt1 (lerobot-eval), or let the server pick them per
# request from the client's unnorm_key.
#
# Where the ids come from:
# - IPEC-COMMUNITY/bridge_orig_lerobot and IPEC-COMMUNITY/fractal20220817_data_lerobot: StarVLA's
#   model zoo, github.com/starVLA/docs src/content/docs/model-zoo.md ("Dataset references:
#   [Bridge](https://huggingface.co/datasets/IPEC-COMMUNITY/bridge_orig_lerobot) and
#   [Fractal](https://huggingface.co/datasets/IPEC-COMMUNITY/fractal20220817_data_lerobot)"),
#   the data of its Bridge + RT-1 SimplerEnv checkpoints.
# - Equal weights: StarVLA's mixture "bridge_rt_1" = [(bridge_orig_1.0.0_lerobot, 1.0),
#   (fractal20220817_data_0.1.0_lerobot, 1.0)] in github.com/starVLA/starVLA
#   examples/SimplerEnv/train_files/data_registry/data_config.py.
# - Camera keys: Bridge's "image_0" (OxeBridgeDataConfig.video_keys there; the IPEC set has
#   image_0..image_3, `cameras:` keeps image_0 only, the others are never decoded) and Fractal's
#   "observation.images.image" (examples/SimplerEnv/train_files/fractal_modality.json); both are
#   renamed onto one policy camera. State: 8 values each, action: 7 each (same files).
#
# Both published sets are LeRobot v2.0; LeRobot 0.6.1 reads v3.0. Convert each once, offline
# (q01/q99 and every statistic pi05_layerroute's quantile mode needs are computed locally):
#   lerobot-layerroute-prepare --input_dir=RAW/IPEC-COMMUNITY/bridge_orig_lerobot \
#     --output_dir=DIR/IPEC-COMMUNITY/bridge_orig_lerobot --cameras=observation.images.image_0
#   lerobot-layerroute-prepare --input_dir=RAW/IPEC-COMMUNITY/fractal20220817_data_lerobot \
#     --output_dir=DIR/IPEC-COMMUNITY/fractal20220817_data_lerobot
# (RAW: where `huggingface-cli download ... --repo-type dataset --local-dir` put them). Training's
# pre-flight (and --dry-run) refuses a source that is still v2.x, has no statistics or an
# unreadable data file, naming the source and the file.
name: simplerenv_bridge_rt1
sources:
  - repo_id: IPEC-COMMUNITY/bridge_orig_lerobot
    name: bridge
    weight: 1.0
    cameras: [observation.images.image_0]
    rename_map: {observation.images.image_0: observation.images.primary}
    stats_group: oxe_bridge
  - repo_id: IPEC-COMMUNITY/fractal20220817_data_lerobot
    name: fractal
    weight: 1.0
    rename_map: {observation.images.image: observation.images.primary}
    stats_group: oxe_rt1
