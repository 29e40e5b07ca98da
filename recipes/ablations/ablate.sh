#!/usr/bin/env bash
# Shared launcher of the ablation scripts in recipes/ablations/ (sourced by them): ablation_run.
#
#   ablation_run TABLE POLICY_TYPE [ARG...]
#     lerobot-layerroute-ablate (python -m lerobot_layerroute.ablate) for one table of the paper
#     on LIBERO with the paper's budget (App. "Training configuration", recipes/launch.sh
#     paper_run): 30K steps, 8 GPUs x micro-batch 32 = global batch 256 (checked), seeds
#     7 / 42 / 41, a checkpoint every 5K steps (each one's routing is analysed), the pi05 runs on
#     DDP and the StarVLA runs on DeepSpeed ZeRO-2; every endpoint checkpoint is evaluated with
#     lerobot-eval --env.type=libero on the four suites, 50 episodes per task.
#     TABLE: components (Table 6), route-controls (Table 7), route-controls-supp (App. Table 11).
#     Both tables of a policy share OUTPUT_ROOT/libero_<policy>/runs: the static and full
#     (current-state) runs are trained once.
#   ARGs come last, so they win (--dry-run prints every command; --seeds=7 runs one seed, ...).
#   Environment: PYTHON (default: python), ACCELERATE, ACCELERATE_ARGS (multi-node), RECIPE,
#     DATASET_REPO_ID, DATASET_ROOT, OUTPUT_ROOT, WANDB_MODE, PRETRAINED_PATH (pi05 base weights),
#     EVAL_DEVICE (default: cuda).
# Disk: every checkpoint is kept for the analysis (--trainer.keep_last_checkpoints=0); pass
#   --train.trainer.keep_last_checkpoints=3 --analysis_checkpoints=last to keep three.
ABLATIONS_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
RECIPES_DIR="$(cd "$ABLATIONS_DIR/.." && pwd)"

ablation_run() {
  local table="$1" policy="$2"
  shift 2
  local recipe
  local -a policy_args
  case "$policy" in
    pi05_layerroute)
      recipe=accelerate/ddp_8gpu.yaml
      policy_args=("--train.policy.pretrained_path=${PRETRAINED_PATH:-lerobot/pi05_base}"
                   --train.policy.gradient_checkpointing=true) ;;
    starvla_layerroute)
      recipe=accelerate/deepspeed_zero2_8gpu.yaml
      policy_args=() ;;
    *) echo "ablation_run: unknown policy type '$policy' (pi05_layerroute, starvla_layerroute)" >&2; return 2 ;;
  esac
  local -a cmd=(
    "${PYTHON:-python}" -m lerobot_layerroute.ablate
    "--table=$table"
    "--policy=$policy"
    --seeds=7,42,41
    "--dataset.repo_id=${DATASET_REPO_ID:-HuggingFaceVLA/libero}"
    ${DATASET_ROOT:+"--dataset.root=$DATASET_ROOT"}
    --env.type=libero
    --env.tasks=libero_spatial,libero_object,libero_goal,libero_10
    --long_task=libero_10
    --steps=30000
    --batch_size=32
    --save_freq=5000
    "--recipe=$RECIPES_DIR/${RECIPE:-$recipe}"
    --eval_episodes=50
    --eval_batch_size=10
    --eval_seed=1000
    --analysis_samples=512
    "--output_dir=${OUTPUT_ROOT:-outputs/ablations}/libero_$policy"
    "${policy_args[@]}"
    --train.policy.push_to_hub=false
    --train.trainer.global_batch_size=256
    --train.num_workers=8
    --train.log_freq=100
    --train.routing_diagnostics_freq=1000
    --train.wandb.enable=true
    --train.wandb.project=layerroute-ablations
    "--train.wandb.mode=${WANDB_MODE:-online}"
    "--eval.policy.device=${EVAL_DEVICE:-cuda}"
    "--analyze.device=${EVAL_DEVICE:-cuda}"
    "$@"
  )
  exec "${cmd[@]}"
}
