# Two "machines" of one process each on this host (127.0.0.1), DeepSpeed ZeRO-2 on CPU ranks
# (gloo): the simulated 2-machine run of the tests (tests/test_slurm_multinode.py), started
# once per machine rank like the multi-node template. The port is set per run
# (--main_process_port, from MAIN_PROCESS_PORT in recipes/slurm/multinode.sbatch).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_config_file: recipes/deepspeed/zero2_auto.json
  deepspeed_multinode_launcher: standard
  zero3_init_flag: false
num_machines: 2
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29500
rdzv_backend: static
same_network: true
use_cpu: false
