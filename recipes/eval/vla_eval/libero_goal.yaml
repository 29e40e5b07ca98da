# LIBERO goal suite (10 tasks x 50 episodes); server command and conventions: _libero_base.yaml.
extends: _libero_base.yaml
output_dir: ./results/libero_goal
benchmarks:
  - benchmark: vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark
    subname: libero_goal
    mode: sync
    episodes_per_task: 50
    params:
      suite: libero_goal
      seed: 7
      num_steps_wait: 10
      send_wrist_image: true
      send_state: true
