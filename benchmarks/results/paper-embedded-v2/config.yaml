tasks: urban
seed: 0
seeds:
- 0
- 1
- 2
device: cpu
env:
  backend: metadrive
  obs_size: 64
  frame_stack: 3
  top_down_distance: 30.0
  reward:
    progress: 1.0
    progress_clip: 10.0
    speed: 0.05
    damage: 2.0e-05
    sidewalk: 2.0
    opposite: 2.0
    success: 0.0
    collision: 0.0
  perception_effects: true
  success_on_route_completion: 0.95
  carla_servers:
  - host: 127.0.0.1
    port: 2000
  carla_timeout: 10.0
  carla_tm_port: 8000
  carla_camera: false
sampler:
  kind: process
  num_workers: 2
  envs_per_task: 1
  step_timeout: 60.0
  max_restarts: 5
  ray_address: null
  lockstep: true
  torch_threads: 0
model:
  channels:
  - 16
  - 32
  - 32
  hidden: 128
  shared_encoder: false
  init_log_std: -0.5
  min_log_std: -3.0
inner:
  alpha: 0.1
  omega: 0.05
  gamma: 0.99
  n_step: 10
  segment_steps: 100
  steps: 1
  fresh_data: true
  entropy_coef: 0.0
  normalize_delta: true
  max_grad_norm: 10.0
meta:
  beta: 0.0003
  critic_lr: 0.001
  meta_batch: 4
  variant: second_order
  dice: false
  iterations: 40
  env_step_budget: 0
  max_grad_norm: 1.0
pretrain:
  lr: 0.0003
  critic_lr: 0.001
  tasks_per_iteration: 4
  env_step_budget: 0
adapt:
  steps: 10000
  steps_per_update: 20
  lr: 0.02
  critic_lr: 0.01
  max_kl: 0.01
  optimizer: sgd
  groups:
  - unseen
  - seen
  tasks_per_group: 2
  seen_tasks: 1
  few_shot_updates:
  - 0
  - 1
  - 2
  - 5
  - 10
  - 50
  - 500
run:
  root: /work/main/runs
  name: paper-embedded
  checkpoint_every: 1
  tensorboard: true
