# lerobot-train --config_path=configs/fetch_push_cpu.yaml --dataset.root=<dataset dir>
# The reduced CurveFlow used by examples/main_job.py (fits a 2-core CPU); Fetch layouts.
dataset:
  repo_id: local/curveflow_fetch_push
policy:
  type: curveflow
  device: cpu
  push_to_hub: false
  state_layout: ["position:3", "position:3", "scalar:2"]
  action_layout: ["vector:3", "scalar:1"]
  num_points: 256
  down_dims: [64, 128, 256]
  encoder_num_layers: 1
  time_embed_dim: 64
  optimizer_lr: 0.001
  scheduler_warmup_steps: 50
  ema_decay: 0.99
steps: 1500
batch_size: 32
num_workers: 1
save_freq: 1500
log_freq: 100
seed: 0
wandb:
  enable: false
