# cpu_ddp_2proc.yaml with bf16 autocast: two local processes with DDP (gloo on a CPU-only
# host), the pi05 paper recipe's precision (issue 20). Used by tests/test_training_bf16.py.
# NB: `use_cpu: true` (or `accelerate launch --cpu`) would start ONE process only.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
rdzv_backend: static
same_network: true
mixed_precision: bf16
dynamo_config: {}
