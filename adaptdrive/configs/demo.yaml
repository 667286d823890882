# `adaptdrive demo` / `make demo`: a small but real compare on the embedded default (MetaDrive,
# urban suite), in the regime where the agents learn to drive (configs/learning.yaml: the lidar/
# state observation with MLPs, GAE targets, Pre-RL reusing each batch PPO-style, MetaDrive's
# terminal reward values): meta-trains (50k env steps), pretrains on the same budget, adapts
# Meta-RL, Pre-RL and Rand-RL on 2 unseen and 2 seen tasks, writes the report, and records one
# mean-action episode of the Pre-RL policy on a seen task as a GIF into it. Measured 6 min 5 s on
# the 2-core machine (2026-12-16, quiet, venv present; README).
tasks: urban
seeds: [0]
env: {backend: metadrive, observation: state, reward: {success: 10.0, collision: 5.0, off_road: 5.0}}
sampler: {kind: process, num_workers: 2, learn_threads: 1}
inner: {advantage: gae, gae_lambda: 0.95, segment_steps: 256}
meta: {meta_batch: 2, iterations: 100000, env_step_budget: 50000}
pretrain: {tasks_per_iteration: 2, segment_steps: 512, epochs: 10, minibatches: 16, clip_ratio: 0.2}
adapt: {steps: 1500, steps_per_update: 20, lr: 0.02, critic_lr: 0.01, max_kl: 0.01, tasks_per_group: 2,
        groups: [unseen, seen]}
run: {root: runs, eval_every: 25}
