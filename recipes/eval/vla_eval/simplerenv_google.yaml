# SimplerEnv Google robot (Fractal) visual matching with vla-eval (vla-eval==0.8.0). Serve first:
#
#   lerobot-layerroute-serve --protocol vla-eval --profile simplerenv-google \
#       --profile-option gripper=raw \
#       --checkpoint outputs/train/checkpoints/last/pretrained_model --device cuda --port 8000
#
# vla-eval's gripper_mode: sticky already turns the [0, 1] open amount into SimplerEnv's sticky
# relative command (15 repeats), so the profile leaves the gripper raw (gripper=raw) and only converts
# the Euler rotation delta to axis-angle. Clients that step SimplerEnv directly drop gripper=raw
# and get the sticky relative gripper from the server.
# Then: vla-eval run --config recipes/eval/vla_eval/simplerenv_google.yaml
server:
  url: ws://localhost:8000
  timeout: 120
output_dir: ./results/simplerenv_google
benchmarks:
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: google_robot_pick_coke_can
    episodes_per_task: 50
    params: {task_name: google_robot_pick_coke_can, gripper_mode: sticky, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: google_robot_move_near
    episodes_per_task: 50
    params: {task_name: google_robot_move_near, gripper_mode: sticky, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: google_robot_open_drawer
    episodes_per_task: 50
    params: {task_name: google_robot_open_drawer, gripper_mode: sticky, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: google_robot_close_drawer
    episodes_per_task: 50
    params: {task_name: google_robot_close_drawer, gripper_mode: sticky, success_mode: truncation}
