# SimplerEnv training mixture (paper, App. "Cross-benchmark execution"): "the same LeRobot
# conversions of Bridge and RT-1, with equal source probability and benchmark-specific
# normalization" -> two sources, weight 1 each, each normalised with its own statistics.
# Used by recipes/runs/simplerenv/*.sh (paper_run in recipes/launch.sh):
#   --dataset.mixture=recipes/mixtures/simplerenv_bridge_rt1.yaml [--dataset.root=DIR]
# With --dataset.root=DIR a source is read from DIR/<repo_id>; without it, from the LeRobot
# cache ($HF_LEROBOT_HOME/<repo_id>) or the Hub. Evaluate one benchmark's side with
# --policy.norm_source=bridge (WidowX) or --policy.norm_source=fractal (Google Robot).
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
# - Camera keys: Bridge's single view "image_0" (OxeBridgeDataConfig.video_keys there) and
#   Fractal's "observation.images.image" (examples/SimplerEnv/train_files/fractal_modality.json);
#   both are renamed onto one policy camera. State: 8 values each, action: 7 each (same files).
#
# LeRobot 0.6.1 reads datasets in the v3.0 layout; a v2.x copy is converted once with
#   python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=ID --root=DIR/ID --push-to-hub=false
# and pi05_layerroute (quantile normalisation) needs q01/q99 statistics:
#   python -m lerobot.scripts.augment_dataset_quantile_stats --repo-id=ID --root=DIR/ID
name: simplerenv_bridge_rt1
sources:
  - repo_id: IPEC-COMMUNITY/bridge_orig_lerobot
    name: bridge
    weight: 1.0
    rename_map: {observation.images.image_0: observation.images.primary}
  - repo_id: IPEC-COMMUNITY/fractal20220817_data_lerobot
    name: fractal
    weight: 1.0
    rename_map: {observation.images.image: observation.images.primary}
