# RoboCasa-GR1 training mixture (paper, App. "Cross-benchmark execution"): "the same 24-dataset
# mixture, equal source probability" -> 24 sources (one per tabletop task), weight 1 each, each
# normalised with its own statistics. Used by recipes/runs/robocasa_gr1/*.sh (paper_run in
# recipes/launch.sh): --dataset.mixture=recipes/mixtures/robocasa_gr1_24.yaml --dataset.root=DIR
#
# The 24 datasets are folders of one Hub dataset, nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
# (GR00T N1.5's simulation data). LeRobot loads a dataset by directory, so each source's `root`
# is its folder under --dataset.root=DIR: download them once, e.g.
#   huggingface-cli download nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim --repo-type dataset \
#     --include 'gr1_unified.*_GR1ArmsAndWaistFourierHands_1000/*' --local-dir DIR
# LeRobot 0.6.1 reads the v3.0 layout: convert each folder once with
#   python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=ID --root=DIR/FOLDER --push-to-hub=false
# (and add q01/q99 for pi05_layerroute: python -m lerobot.scripts.augment_dataset_quantile_stats).
# Evaluate with --policy.norm_source=<task name below> (each task's own statistics).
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
# The GR1 state is 44 values of which the policies use 29 (policy.observation_transforms:
# layerroute_state_select / layerroute_joint_sincos, lerobot_layerroute/policies/observation_transforms.py).
name: robocasa_gr1_24
sources:
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPBottleToCabinetClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPBottleToCabinetClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPCanToDrawerClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPCanToDrawerClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPCupToDrawerClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPCupToDrawerClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPMilkToMicrowaveClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPMilkToMicrowaveClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPPotatoToMicrowaveClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPPotatoToMicrowaveClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PnPWineToCabinetClose_GR1ArmsAndWaistFourierHands_1000
    name: PnPWineToCabinetClose
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToBasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToBasketSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToCardboardboxSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToPanSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToPanSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToPotSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToPotSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromCuttingboardToTieredbasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromCuttingboardToTieredbasketSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToBasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToBasketSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToBowlSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToBowlSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToPlateSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlacematToTieredshelfSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlacematToTieredshelfSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToBowlSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToBowlSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToCardboardboxSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToPanSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToPanSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromPlateToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromPlateToPlateSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToCardboardboxSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToCardboardboxSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToPlateSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToPlateSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToPotSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToPotSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToTieredbasketSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToTieredbasketSplitA
    weight: 1.0
  - repo_id: nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim
    root: gr1_unified.PosttrainPnPNovelFromTrayToTieredshelfSplitA_GR1ArmsAndWaistFourierHands_1000
    name: PosttrainPnPNovelFromTrayToTieredshelfSplitA
    weight: 1.0
