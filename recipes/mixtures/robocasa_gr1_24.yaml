# RoboCasa-GR1 training mixture (paper, App. "Cross-benchmark execution"): "the same 24-dataset
# mixture, equal source probability" -> 24 sources (one per tabletop task), weight 1 each. Used by
# recipes/runs/robocasa_gr1/*.sh (paper_run in recipes/launch.sh):
#   --dataset.mixture=recipes/mixtures/robocasa_gr1_24.yaml --dataset.root=DIR
#
# Statistics: one group, `gr1`, for all 24 tasks (issue 21), as StarVLA keys them (one
# embodiment tag; its RoboCasa client sends unnorm_key=gr1): the tasks' statistics merged by
# `stats_merge` (min_max: StarVLA's default percentile mixing, means and stds weighted by the
# sampling weights). Evaluate with --policy.norm_source=gr1 (lerobot-eval), or let the server
# take the client's unnorm_key.
#
# The 24 datasets are folders of one Hub dataset, nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
# (GR00T N1.5's simulation data), in LeRobot v2.0 with float64 state/action; LeRobot 0.6.1 reads
# v3.0. Download them once, e.g.
#   huggingface-cli download nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim --repo-type dataset \
#     --include 'gr1_unified.*_GR1ArmsAndWaistFourierHands_1000/*' --local-dir RAW
# and convert each folder once, offline, into DIR/FOLDER (v3.0, float32, q01/q99 computed locally):
#   for f in RAW/gr1_unified.*_GR1ArmsAndWaistFourierHands_1000; do
#     lerobot-layerroute-prepare --input_dir="$f" --output_dir="DIR/$(basename "$f")"; done
# Each source's `root` is its folder under --dataset.root=DIR. GR00T keeps the prompt in
# `annotation.human.coarse_action` (meta/modality.json names it; tasks.jsonl index 0 is the empty
# string): the prepare command writes that annotation's text as each frame's task, so the prepared
# folders need no `task_from:` (a source keeping GR00T's task_index would: `task_from:
# annotation.human.coarse_action`; training's pre-flight refuses a frame whose task is empty).
#
# Where the ids come from:
# - the repository: github.com/starVLA/starVLA
#   examples/Robocasa_tabletop/train_files/download_gr00t_ft_data.py
#   (REPO_ID = "nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim", FOLDERS = the 24 below),
#   GR00T N1.5's simulation fine-tuning data (the "Dataset" link and the robocasa-gr1-tabletop-tasks
#   section of the GR00T N1.5 README of github.com/NVIDIA/Isaac-GR00T; today's README is GR00T 2's);
# - the 24 folders and their equal weights: StarVLA's mixture "fourier_gr1_unified_1000" (24 x
#   weight 1.0) in github.com/starVLA/starVLA
#   examples/Robocasa_tabletop/train_files/data_registry/data_config.py.
# The GR1 state and action are 44 values of which the policies use 29 (left_arm, right_arm,
# left_hand, right_hand, waist: StarVLA's RoboCasa evaluator order). A mixture file holds data
# only (the fields `policy` are not valid for MixtureConfig): the run scripts set the policy side,
# --policy.observation_transforms / --policy.action_transforms (paper_run in recipes/launch.sh;
# lerobot_layerroute/policies/observation_transforms.py). `--dry-run` prints, per source, the
# cameras, state and action sizes that reach the model.
name: robocasa_gr1_24
sources:
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPBottleToCabinetClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPBottleToCabinetClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPCanToDrawerClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPCanToDrawerClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPCupToDrawerClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPCupToDrawerClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPMilkToMicrowaveClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPMilkToMicrowaveClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPPotatoToMicrowaveClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPPotatoToMicrowaveClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPWineToCabinetClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPWineToCabinetClose
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToBasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToBasketSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToCardboardboxSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToPanSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToPanSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToPotSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToPotSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToTieredbasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToTieredbasketSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToBasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToBasketSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToBowlSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToBowlSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToPlateSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToTieredshelfSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToTieredshelfSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToBowlSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToBowlSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToCardboardboxSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToPanSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToPanSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToPlateSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToCardboardboxSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToPlateSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToPotSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToPotSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToTieredbasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToTieredbasketSplitA
    weight: 1.0
    stats_group: gr1
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToTieredshelfSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToTieredshelfSplitA
    weight: 1.0
    stats_group: gr1
