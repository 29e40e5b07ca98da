#!/usr/bin/env bash
#SBATCH --job-name=layerroute
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --exclusive
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=%x-%j.out
#
# Multi-node training under SLURM: the same `accelerate launch` (lerobot-layerroute-launch, whose exit status is the ranks') on every node (one srun task
# per node), each with its machine rank, through a paper run script (recipes/runs/...) and
# recipes/launch.sh's layerroute_launch. Submit from the repository root (on a filesystem
# every node sees):
#
#   OUTPUT_ROOT=/shared/ckpt sbatch recipes/slurm/multinode.sbatch recipes/runs/libero/starvla_layerroute_seed7.sh [ARG...]
#   sbatch --nodes=4 ... (then edit num_machines / num_processes of the recipe to match)
#   recipes/slurm/multinode.sbatch --dry-run RUN_SCRIPT [ARG...]   # print what this node would run
#
# Per node it resolves, from SLURM's variables (each may be overridden):
#   machine rank   MACHINE_RANK, else SLURM_NODEID, else SLURM_PROCID
#   machines       SLURM_NNODES (SLURM_JOB_NUM_NODES); must equal the recipe's num_machines
#   main address   MAIN_PROCESS_IP (or MASTER_ADDR), else the first host of SLURM_JOB_NODELIST
#                  (`scontrol show hostnames`; without scontrol the first name of the list)
#   main port      MAIN_PROCESS_PORT (or MASTER_PORT), else 20000 + SLURM_JOB_ID % 20000
#   recipe         RECIPE (relative to recipes/), default accelerate/deepspeed_zero2_multinode.yaml
# and runs RUN_SCRIPT with RECIPE and ACCELERATE_ARGS="--machine_rank R --main_process_ip IP
# --main_process_port P $ACCELERATE_ARGS" (launch.sh's hook). The GPUs per node (the recipe's
# num_processes / num_machines) are checked against SLURM_GPUS_ON_NODE where SLURM sets it.
#
# Resume: when the run's --output_dir (read from RUN_SCRIPT's own command line) holds
# checkpoints/last, --resume=true is added, so a requeued job (#SBATCH --requeue: preemption,
# node failure, `scontrol requeue JOBID`) continues exactly where its last checkpoint was;
# an explicit --resume=... among the ARGs wins. OUTPUT_ROOT must be on shared storage.
#
# --dry-run (before RUN_SCRIPT): print the resolved values and this node's command
# (KEY=VALUE lines, COMMAND= shell-quoted), launch nothing. Works outside SLURM with the
# SLURM_* variables set. LAYERROUTE_NODE_TASK=1 marks one node's task (srun sets it; set it
# to run one node's part by hand); LAYERROUTE_REPO names the repository if not found.
set -euo pipefail

die() { echo "multinode.sbatch: $*" >&2; exit 2; }

dry_run=0
if [[ "${1:-}" == "--dry-run" ]]; then dry_run=1; shift; fi
[[ $# -ge 1 ]] || die "usage: multinode.sbatch [--dry-run] RUN_SCRIPT [ARG...]"
run_script="$1"
shift

# sbatch runs a spool copy of this file: find the repository some other way than its path.
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if [[ -n "${LAYERROUTE_REPO:-}" ]]; then
  repo="$LAYERROUTE_REPO"
elif [[ -f "$here/../launch.sh" ]]; then
  repo="$(cd "$here/../.." && pwd)"
else
  repo="${SLURM_SUBMIT_DIR:-$PWD}"
fi
[[ -f "$repo/recipes/launch.sh" ]] || die "cannot find the repository (no $repo/recipes/launch.sh): submit from its root or set LAYERROUTE_REPO"
[[ -f "$run_script" ]] || die "no run script $run_script"

export RECIPE="${RECIPE:-accelerate/deepspeed_zero2_multinode.yaml}"
recipe_file="$repo/recipes/$RECIPE"
[[ -f "$recipe_file" ]] || die "no recipe $recipe_file (RECIPE is relative to recipes/)"

recipe_value() { sed -n "s/^$1:[[:space:]]*\([0-9][0-9]*\).*/\1/p" "$recipe_file" | head -n1; }

first_host() {  # first host name of a SLURM node list
  local list="$1" first
  if command -v scontrol >/dev/null 2>&1 && first="$(scontrol show hostnames "$list" 2>/dev/null | head -n1)" && [[ -n "$first" ]]; then
    echo "$first"
    return
  fi
  first="${list%%,*}"
  if [[ "$list" =~ ^([^,\[]*)\[([^]]*)\](.*)$ ]]; then  # prefix[01-04,07]suffix -> prefix01suffix
    local inner="${BASH_REMATCH[2]}"
    inner="${inner%%,*}"
    first="${BASH_REMATCH[1]}${inner%%-*}"
    local rest="${BASH_REMATCH[3]}"
    first="$first${rest%%,*}"
  fi
  echo "$first"
}

output_dir_and_resume() {  # prints the run's --output_dir and whether to resume it
  local -a words
  mapfile -t words < <(LAYERROUTE_PRINT_CMD=1 bash "$run_script" "$@")
  local out="" explicit=""
  for w in "${words[@]}"; do
    case "$w" in
      --output_dir=*) out="${w#--output_dir=}" ;;
      --resume=*|--resume) explicit=1 ;;
    esac
  done
  local resume=false
  if [[ -z "$explicit" && -n "$out" && -e "$out/checkpoints/last" ]]; then resume=true; fi
  printf '%s\n%s\n' "$out" "$resume"
}

num_machines="${SLURM_NNODES:-${SLURM_JOB_NUM_NODES:-1}}"
recipe_machines="$(recipe_value num_machines)"
recipe_processes="$(recipe_value num_processes)"
if [[ -n "$recipe_machines" && "$recipe_machines" != "$num_machines" ]]; then
  die "the job has $num_machines node(s) but $RECIPE says num_machines: $recipe_machines; edit the recipe (num_machines, num_processes) or the allocation"
fi
if [[ -n "${SLURM_GPUS_ON_NODE:-}" && -n "$recipe_processes" && -n "$recipe_machines" ]]; then
  per_node=$((recipe_processes / recipe_machines))
  [[ "$SLURM_GPUS_ON_NODE" == "$per_node" ]] || die "SLURM gives $SLURM_GPUS_ON_NODE GPU(s) per node but $RECIPE runs $per_node process(es) per node"
fi

if [[ -z "${LAYERROUTE_RESUME:-}" ]]; then
  mapfile -t resolved < <(output_dir_and_resume "$@")
  export LAYERROUTE_OUTPUT_DIR="${resolved[0]:-}" LAYERROUTE_RESUME="${resolved[1]:-false}"
fi

# The batch step: one task per node, all of them with the same resume decision.
if [[ $dry_run == 0 && -n "${SLURM_JOB_ID:-}" && -z "${LAYERROUTE_NODE_TASK:-}" ]]; then
  command -v srun >/dev/null 2>&1 || die "srun not found (inside a SLURM job?)"
  export LAYERROUTE_NODE_TASK=1 LAYERROUTE_REPO="$repo"
  exec srun --nodes="$num_machines" --ntasks="$num_machines" --ntasks-per-node=1 --kill-on-bad-exit=1 \
    bash "$repo/recipes/slurm/multinode.sbatch" "$run_script" "$@"
fi

# One node's task.
machine_rank="${MACHINE_RANK:-${SLURM_NODEID:-${SLURM_PROCID:-0}}}"
main_ip="${MAIN_PROCESS_IP:-${MASTER_ADDR:-}}"
if [[ -z "$main_ip" ]]; then
  [[ -n "${SLURM_JOB_NODELIST:-${SLURM_NODELIST:-}}" ]] || die "no main address: set MAIN_PROCESS_IP or SLURM_JOB_NODELIST"
  main_ip="$(first_host "${SLURM_JOB_NODELIST:-${SLURM_NODELIST:-}}")"
fi
main_port="${MAIN_PROCESS_PORT:-${MASTER_PORT:-$((20000 + ${SLURM_JOB_ID:-9500} % 20000))}}"
(( machine_rank >= 0 && machine_rank < num_machines )) || die "machine rank $machine_rank is not in [0, $num_machines)"

export ACCELERATE_ARGS="--machine_rank $machine_rank --main_process_ip $main_ip --main_process_port $main_port${ACCELERATE_ARGS:+ $ACCELERATE_ARGS}"
args=("$@")
if [[ "$LAYERROUTE_RESUME" == true ]]; then args+=(--resume=true); fi

if [[ $dry_run == 1 ]]; then
  mapfile -t cmd < <(LAYERROUTE_PRINT_CMD=1 bash "$run_script" "${args[@]}")
  echo "MACHINE_RANK=$machine_rank"
  echo "NUM_MACHINES=$num_machines"
  echo "MAIN_PROCESS_IP=$main_ip"
  echo "MAIN_PROCESS_PORT=$main_port"
  echo "RECIPE=$recipe_file"
  echo "OUTPUT_DIR=$LAYERROUTE_OUTPUT_DIR"
  echo "RESUME=$LAYERROUTE_RESUME"
  printf 'COMMAND='
  printf '%q ' "${cmd[@]}"
  echo
  exit 0
fi
echo "multinode.sbatch: node $machine_rank/$num_machines on $(hostname), main $main_ip:$main_port, resume=$LAYERROUTE_RESUME" >&2
exec bash "$run_script" "${args[@]}"
