# LIBERO object suite (10 tasks x 50 episodes); server command and conventions: _libero_base.yaml.
extends: _libero_base.yaml
output_dir: ./results/libero_object
benchmarks:
  - benchmark: vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark
    subname: libero_object
    mode: sync
    episodes_per_task: 50
    params:
      suite: libero_object
      seed: 7
      num_steps_wait: 10
      send_wrist_image: true
      send_state: true
