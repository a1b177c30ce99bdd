# CURVEFLOW_FAST_READER=1 lerobot-train --config_path=configs/fetch_push_cpu.yaml --dataset.root=<dataset dir>
# The reduced CurveFlow used by examples/main_job.py (fits a 2-core CPU). State and action layouts come
# from the dataset (written by the collector). Collect the dataset
# with `curveflow-collect --num-points 256` so that the fast reader's cached clouds are the policy's.
dataset:
  repo_id: local/curveflow_fetch_push
policy:
  type: curveflow
  device: cpu
  push_to_hub: false
  num_points: 256
  canonical_network: state  # the frame's yaw from the gripper -> goal direction (held-out sectors: README)
  encoder_type: dp3
  dp3_channels: [32, 64, 128]
  down_dims: [64, 128, 256]
  time_embed_dim: 64
  optimizer_lr: 0.001
  scheduler_warmup_steps: 200
steps: 4000
batch_size: 32
num_workers: 0
save_freq: 1000
log_freq: 100
seed: 0
wandb:
  enable: false
