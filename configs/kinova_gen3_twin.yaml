# lerobot-train --config_path=configs/kinova_gen3_twin.yaml --dataset.root=<twin dataset dir>
# CurveFlow for the Kinova Gen3 (absolute end-effector pose + gripper), reduced for a CPU; see
# examples/kinova/README.md for collecting the twin dataset and running lerobot-rollout.
dataset:
  repo_id: local/curveflow_kinova_sorting
policy:
  type: curveflow
  device: cpu
  push_to_hub: false
  # Layouts (state: ee position, 6-D rotation, gripper, 7 joints; action: ee pose target + gripper) come from
  # the dataset, written by the Kinova collector from robots/kinova_gen3/schema.py.
  num_points: 256
  # No rotation: points, state and actions translated to the tool, never turned. At 4000 steps on the
  # twin's tasks (results/README.md, section 9; 20 held-out layouts, training objects; no rotation against
  # the VN frame from the points) it was ahead where yaw does not decide (sort_shapes 75 against 45%,
  # ring_peg 100 against 95%; one training seed each) and not told apart from it where yaw decides (means
  # over two training seeds: tool_container 20 against 20%, no rotation's two seed-0 runs averaged first;
  # battery_slot 2.5 against 7.5%, 1 against 3 insertions of 40). The VN frame is the paper's: turn it back
  # on with --policy.use_canonical=true.
  use_canonical: false
  down_dims: [64, 128, 256]
  encoder_num_layers: 1
  time_embed_dim: 64
  optimizer_lr: 0.001
  scheduler_warmup_steps: 200
steps: 4000
batch_size: 32
num_workers: 1
save_freq: 1000
log_freq: 100
seed: 0
wandb:
  enable: false
