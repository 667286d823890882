# The paper's protocol on the embedded default (MetaDrive, urban suite), sized for about
# 1-2 hours on a 2-core machine: benchmarks/paper.py runs it and writes
# benchmarks/results/paper-embedded/.
#   - 3 seeds; per seed: MAML meta-training (20 iterations x 4 seen tasks x (100 pre + 100
#     validation) steps = 16,000 env steps), Pre-RL on the same env-step budget, Rand-RL.
#   - test-time adaptation: 10,000 env steps per task at 20 steps per update (500 updates, as in
#     the paper) on 2 unseen tasks and 1 seen task, for each of the three initialisations.
tasks: urban
seeds: [0, 1, 2]
env: {backend: metadrive, obs_size: 64, frame_stack: 3}
sampler: {kind: process, num_workers: 2}
model: {channels: [16, 32, 32], hidden: 128}
inner: {alpha: 0.1, omega: 0.05, gamma: 0.99, n_step: 10, segment_steps: 100, steps: 1}
meta: {meta_batch: 4, iterations: 20, variant: second_order, beta: 0.0003}
pretrain: {tasks_per_iteration: 4}
adapt: {steps: 10000, steps_per_update: 20, groups: [unseen, seen], tasks_per_group: 2, seen_tasks: 1}
run: {root: runs, checkpoint_every: 1}
