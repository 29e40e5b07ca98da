#!/usr/bin/env bash
# Shared launcher of the paper-run scripts in recipes/runs/ (sourced by them): layerroute_launch
# and paper_run, which holds the settings of every paper run.
#
#   layerroute_launch RECIPE ARG...
#     runs  lerobot-layerroute-launch --config_file recipes/RECIPE $ACCELERATE_ARGS \
#             -m lerobot_layerroute.train --trainer.recipe=recipes/RECIPE ARG...
#     The trainer reads the same recipe to check the batch arithmetic and the world size.
#     lerobot-layerroute-launch is `accelerate launch` (same flags) whose exit status is the
#     ranks' (README "Exit statuses"); plain `accelerate launch` reports every failure as 1.
#
#   --dry-run among the ARGs: resolve and print the configuration in this one process
#     (JSON on stdout), launch nothing.
#   Environment: PYTHON (default: python), LAUNCHER (default: lerobot-layerroute-launch),
#     ACCELERATE_ARGS (extra launcher flags, e.g. "--machine_rank 1 --main_process_ip HOST"),
#     LAYERROUTE_PRINT_CMD=1 (print the command, one word per line, instead of running it).
RECIPES_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

layerroute_launch() {
  local recipe="$1"
  [[ "$recipe" == /* ]] || recipe="$RECIPES_DIR/$recipe"
  shift
  local -a cmd
  if [[ " $* " == *" --dry-run "* ]]; then
    cmd=("${PYTHON:-python}" -m lerobot_layerroute.train "--trainer.recipe=$recipe" "$@")
  else
    # shellcheck disable=SC2206  # ACCELERATE_ARGS is a list of words on purpose
    cmd=("${LAUNCHER:-lerobot-layerroute-launch}" --config_file "$recipe" ${ACCELERATE_ARGS:-}
         -m lerobot_layerroute.train "--trainer.recipe=$recipe" "$@")
  fi
  if [[ -n "${LAYERROUTE_PRINT_CMD:-}" ]]; then
    printf '%s\n' "${cmd[@]}"
    return 0
  fi
  exec "${cmd[@]}"
}

# paper_run BENCHMARK POLICY_TYPE SEED [ARG...]
#   One paper run (§5.1, App. "Training configuration"): the benchmark fixes the steps and
#   the default dataset, the policy type the recipe (pi05: DDP, StarVLA: DeepSpeed ZeRO-2)
#   and its own flags; optimizer and schedule are the policy's preset. Every run: 8 GPUs x
#   micro-batch 32 x accumulation 1 = global batch 256. ARGs come last, so they win.
#   SimplerEnv and RoboCasa-GR1 train on multi-source mixtures (recipes/mixtures/*.yaml: equal
#   source probability, per-source normalisation); DATASET_REPO_ID replaces a mixture with one
#   dataset, DATASET_MIXTURE with another mixture file, DATASET_ROOT is a mixture's base directory.
#   The benchmark also fixes the policy's spaces (App. "Cross-benchmark execution"; issues 20, 21):
#   - SimplerEnv: no state input (--policy.use_state=false), as StarVLA's SimplerEnv models and
#     its SimplerEnv client (which sends none);
#   - RoboCasa-GR1: the 29 action dimensions of StarVLA's RoboCasa evaluator, in its order
#     (left_arm, right_arm, left_hand, right_hand, waist: layerroute_action_select); pi05 sees
#     the same 29 joints of the 44-value state (layerroute_state_select, discretised into its
#     prompt), StarVLA their 58 sines and cosines of the raw angles (layerroute_state_select,
#     layerroute_joint_sincos, STATE IDENTITY) and a 29-wide action head.
#   Environment: DATASET_REPO_ID, DATASET_MIXTURE, DATASET_ROOT, OUTPUT_ROOT, RECIPE (relative to
#     recipes/, or an absolute path), WANDB_MODE, PRETRAINED_PATH (pi05 base weights; set and empty:
#     none, the policy starts from its own initialisation).
GR1_SLICES='[[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]'  # GR1_ARMS_WAIST_SLICES (policies/)
GR1_GROUPS='[7, 7, 6, 6, 3]'                                 # GR1_ARMS_WAIST_GROUPS

paper_run() {
  local benchmark="$1" policy="$2" seed="$3"
  shift 3
  local steps dataset="" mixture="" recipe
  case "$benchmark" in
    libero) steps=30000 dataset=HuggingFaceVLA/libero ;;                     # 4 suites, 1,693 trajectories
    simplerenv) steps=40000 mixture=mixtures/simplerenv_bridge_rt1.yaml ;;  # Bridge + RT-1/Fractal
    robocasa_gr1) steps=100000 mixture=mixtures/robocasa_gr1_24.yaml ;;     # 24 GR1 tasks
    *) echo "paper_run: unknown benchmark '$benchmark' (libero, simplerenv, robocasa_gr1)" >&2; return 2 ;;
  esac
  local -a data_args
  if [[ -n "${DATASET_REPO_ID:-}" || ( -z "$mixture" && -z "${DATASET_MIXTURE:-}" ) ]]; then
    data_args=("--dataset.repo_id=${DATASET_REPO_ID:-$dataset}")
  else
    data_args=("--dataset.mixture=${DATASET_MIXTURE:-$RECIPES_DIR/$mixture}")
  fi
  local -a policy_args
  case "$policy" in
    pi05_layerroute)
      recipe=accelerate/ddp_8gpu.yaml
      local base="${PRETRAINED_PATH-lerobot/pi05_base}"
      # DDP's buckets hold the gradients and AdamW runs fused: the same training, 69 GiB planned
      # per GPU instead of 81.7 GiB, so micro-batch 32 fits 80 GB GPUs (issue 23; bench memory).
      policy_args=(${base:+"--policy.pretrained_path=$base"} --policy.gradient_checkpointing=true
                   --trainer.ddp_gradient_as_bucket_view=true --trainer.adamw_implementation=fused) ;;
    starvla_layerroute)
      recipe=accelerate/deepspeed_zero2_8gpu.yaml
      policy_args=() ;;
    *) echo "paper_run: unknown policy type '$policy' (pi05_layerroute, starvla_layerroute)" >&2; return 2 ;;
  esac
  case "$benchmark:$policy" in
    simplerenv:*) policy_args+=(--policy.use_state=false) ;;
    robocasa_gr1:*)
      policy_args+=('--policy.action_transforms=["layerroute_action_select"]'
                    "--policy.action_transform_args={\"layerroute_action_select\": {\"slices\": $GR1_SLICES}}") ;;&
    robocasa_gr1:pi05_layerroute)
      policy_args+=('--policy.observation_transforms=["layerroute_state_select"]'
                    "--policy.observation_transform_args={\"layerroute_state_select\": {\"slices\": $GR1_SLICES}}") ;;
    robocasa_gr1:starvla_layerroute)
      policy_args+=('--policy.observation_transforms=["layerroute_state_select", "layerroute_joint_sincos"]'
                    "--policy.observation_transform_args={\"layerroute_state_select\": {\"slices\": $GR1_SLICES}, \"layerroute_joint_sincos\": {\"groups\": $GR1_GROUPS}}"
                    '--policy.normalization_mapping={"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "MIN_MAX"}'
                    --policy.max_action_dim=29) ;;
  esac
  local run="${benchmark}_${policy}_seed${seed}"
  layerroute_launch "${RECIPE:-$recipe}" \
    "--policy.type=$policy" \
    "${policy_args[@]}" \
    --policy.push_to_hub=false \
    "${data_args[@]}" \
    ${DATASET_ROOT:+"--dataset.root=$DATASET_ROOT"} \
    "--steps=$steps" \
    --batch_size=32 \
    --trainer.global_batch_size=256 \
    "--seed=$seed" \
    --num_workers=8 \
    --log_freq=100 \
    --save_freq=5000 \
    --trainer.keep_last_checkpoints=3 \
    --wandb.enable=true \
    --wandb.project=layerroute \
    "--wandb.mode=${WANDB_MODE:-online}" \
    "--job_name=$run" \
    "--output_dir=${OUTPUT_ROOT:-outputs/paper}/$run" \
    "$@"
}
