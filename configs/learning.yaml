# The learning benchmark's regime (benchmarks/learning.py): state observation (MetaDrive's 259-d
# lidar/state vector, MLP 256x256), urban seen tasks, 2 workers. Pre-RL is the n-step TD
# actor-critic of the paper with the changes the benchmark measured (GAE(0.95) targets,
# PPO-style reuse of each batch: 10 epochs x 16 minibatches, ratio clip 0.2; every seen task in each
# 4,096-step update; step sizes decayed linearly to 0 over the budget).
tasks: urban
# Reward: the paper's terms plus MetaDrive's own terminal values (+10 at the target, -5 for a
# collision, -5 for leaving the road): with the paper's terms alone a collision costs about 0.3
# (damage 2e-5 x impulse) and the agent learned to drive fast into traffic (benchmark notes).
env: {backend: metadrive, observation: state, reward: {success: 10.0, collision: 5.0, off_road: 5.0}}
sampler: {kind: process, num_workers: 2, learn_threads: 1}
# Initial action noise sigma = exp(-1.5) = 0.22 (the global default is exp(-0.5) = 0.61) and gamma
# 0.995 (an effective horizon of 200 steps, about one episode): with sigma 0.61 the mean action drove
# much faster than the noisy behaviour it was trained on (49 vs 34 km/h into the same bend) and
# Pre-RL's mean-action success stayed at 0.12 up to 344k steps; sigma 0.37 gave 0.38-0.62 and ended
# at 0.62; sigma 0.22 with gamma 0.995 ended at 0.88 (benchmarks/results/learning.json, methods pre,
# pre-std037, pre-std061).
model: {mlp_hidden: [256, 256], init_log_std: -1.5}
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.995}
pretrain: {lr: 0.0003, critic_lr: 0.001, tasks_per_iteration: 8, segment_steps: 512, epochs: 10, minibatches: 16,
           clip_ratio: 0.2, lr_schedule: linear, env_step_budget: 300000}
run: {root: runs/learning, eval_every: 25, eval_episodes: 1, checkpoint_every: 5}
