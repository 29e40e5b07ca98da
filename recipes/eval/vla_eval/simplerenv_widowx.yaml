# SimplerEnv WidowX (Bridge) visual matching with vla-eval (vla-eval==0.8.0). Serve first:
#
#   lerobot-layerroute-serve --protocol vla-eval --profile simplerenv-widowx \
#       --checkpoint outputs/train/checkpoints/last/pretrained_model --device cuda --port 8000
#
# The profile puts vla-eval's one "primary" image on the checkpoint's first camera, converts the
# Euler roll-pitch-yaw delta to the axis-angle the controller reads (--profile-option
# rotation=axis_angle for checkpoints that already predict axis-angle) and binarises the gripper
# (> 0.5 open -> +1, else -1), which vla-eval's gripper_mode: binary then passes through unchanged.
# Then: vla-eval run --config recipes/eval/vla_eval/simplerenv_widowx.yaml
server:
  url: ws://localhost:8000
  timeout: 120
output_dir: ./results/simplerenv_widowx
benchmarks:
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: widowx_spoon_on_towel
    episodes_per_task: 24
    params: {task_name: widowx_spoon_on_towel, gripper_mode: binary, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: widowx_carrot_on_plate
    episodes_per_task: 24
    params: {task_name: widowx_carrot_on_plate, gripper_mode: binary, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: widowx_stack_cube
    episodes_per_task: 24
    params: {task_name: widowx_stack_cube, gripper_mode: binary, success_mode: truncation}
  - benchmark: vla_eval.benchmarks.simpler.benchmark:SimplerEnvBenchmark
    subname: widowx_put_eggplant_in_basket
    episodes_per_task: 24
    params: {task_name: widowx_put_eggplant_in_basket, gripper_mode: binary, success_mode: truncation}
