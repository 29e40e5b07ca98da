# Shared LIBERO settings for vla-eval (allenai/vla-evaluation-harness, vla-eval==0.8.0); the
# libero_*.yaml files extend it. Serve the checkpoint first (LIBERO's conventions: --profile libero):
#
#   lerobot-layerroute-serve --protocol vla-eval --profile libero \
#       --checkpoint outputs/train/checkpoints/last/pretrained_model --device cuda --port 8000 \
#       --camera-map agentview=observation.images.image,wrist=observation.images.wrist --state-key states
#
# (--camera-map targets are your checkpoint's camera keys; the server lists them in its metadata.)
# Then: vla-eval run --config recipes/eval/vla_eval/libero_spatial.yaml
#
# vla-eval's LIBEROBenchmark already flips the 256x256 frames (180 degrees), sends the 8-D state
# [eef_pos, axis-angle, gripper_qpos] as "states" and binarises the gripper by its sign; the libero
# profile leaves those (already upright, renamed) frames alone and its sign binarisation is idempotent.
server:
  url: ws://localhost:8000
  timeout: 120
output_dir: ./results/libero
benchmarks:
  - benchmark: vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark
    mode: sync
    episodes_per_task: 50
    params:
      seed: 7
      num_steps_wait: 10
      send_wrist_image: true
      send_state: true
