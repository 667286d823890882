tasks: /work/main/benchmarks/runs/generalization/drawn-pool8.yaml
seed: 1
seeds:
- 0
device: cpu
env:
  backend: metadrive
  observation: state
  speed_bar: true
  terminate_off_road: true
  obs_size: 64
  frame_stack: 3
  top_down_distance: 30.0
  raster: metadrive
  reward:
    progress: 1.0
    progress_clip: 10.0
    speed: 0.05
    damage: 2.0e-05
    sidewalk: 2.0
    opposite: 2.0
    success: 50.0
    collision: 50.0
    off_road: 50.0
    opposite_step: 2.0
    sidewalk_step: 2.0
  perception_effects: true
  map_cache: 500
  success_on_route_completion: 0.95
  carla_servers:
  - host: 127.0.0.1
    port: 2000
  carla_timeout: 10.0
  carla_tm_port: 8000
  carla_camera: false
  state_history: 4
  state_stack: 0
  time_feature: false
  time_limit: bootstrap
sampler:
  kind: process
  num_workers: 2
  envs_per_task: 1
  step_timeout: 60.0
  max_restarts: 5
  ray_address: null
  lockstep: true
  inference: worker
  torch_threads: 0
  learn_threads: 1
model:
  channels:
  - 16
  - 32
  - 32
  hidden: 128
  mlp_hidden:
  - 256
  - 256
  shared_encoder: false
  init_log_std: -1.5
  min_log_std: -3.0
inner:
  alpha: 0.1
  omega: 0.05
  gamma: 0.999
  n_step: 10
  advantage: gae
  gae_lambda: 0.95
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
  iterations: 20
  env_step_budget: 500000
  max_grad_norm: 1.0
  outer_steps: 1
  outer_clip: 0.2
  outer_minibatches: 1
  outer_minibatch_by: tasks
  inner_procedure: maml
  testtime_updates: 10
  outer_readapt: step
  lr_schedule: constant
  pre_update_weight: 0.0
  critic: meta
pretrain:
  lr: 0.0003
  critic_lr: 0.001
  tasks_per_iteration: 8
  env_step_budget: 500000
  segment_steps: 512
  epochs: 10
  minibatches: 16
  clip_ratio: 0.2
  lr_schedule: linear
  replay_fraction: 0.0
  replay_temperature: 0.3
  replay_staleness: 0.3
  replay_capacity: 2000
adapt:
  steps: 10000
  rule: nn-controller
  steps_per_update: 20
  lr: 0.0
  critic_lr: 0.0
  max_kl: 0.0
  anchor_kl: 0.0
  lr_schedule: constant
  params: all
  optimizer: sgd
  epochs: 10
  minibatches: 16
  clip_ratio: 0.2
  target_kl: 0.0
  critic_warmup_steps: 0
  optimizer_state: fresh
  groups:
  - unseen
  - seen
  tasks_per_group: 0
  seen_tasks: 0
  few_shot_updates:
  - 0
  - 1
  - 2
  - 5
  - 10
  - 50
  - 500
  eval_at: []
  eval_steps: []
  eval_episodes: 1
  eval_scenarios: fixed
  eval_stop: horizon
  methods:
  - meta
  - pre
  - rand
  finetune_lr: 0.0
  finetune_critic_lr: 0.0
  method_rules: {}
  selection: null
  select: null
run:
  root: /work/main/benchmarks/runs/generalization
  name: pre-pool8-s1
  checkpoint_every: 5
  eval_every: 244
  eval_episodes: 1
  eval_tasks: 1
  eval_groups:
  - heldout
  - unseen
  - seen
  - validation
  eval_group_episodes: 100
  select_on: none
  tensorboard: true
  train_from: ''
  collapse_window: 5
  collapse_episodes: 2
  collapse_reward_range: 0.02
demo:
  task: unseen-heavy-night
  meta_agent: zoo:meta-urban
  pre_agent: zoo:pre-urban
  show:
  - meta
  - pre
