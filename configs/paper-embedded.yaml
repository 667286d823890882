# The paper's protocol on the embedded default (MetaDrive, urban suite), sized for about
# 1-2 hours on a 2-core machine: benchmarks/paper.py runs it and writes
# benchmarks/results/paper-embedded/.
#   - 3 seeds; per seed: MAML meta-training (40 iterations x 4 seen tasks x (100 pre + 100
#     validation) steps = 32,000 env steps), Pre-RL on the same env-step budget, Rand-RL.
#   - test-time adaptation: 10,000 env steps per task at 20 steps per update (500 updates, as in
#     the paper) on 2 unseen tasks and 1 seen task, for each of the three initialisations.
#   - v2 (after the v1 run, benchmarks/results/paper-embedded-v1/, failed claim 1): twice the
#     meta-training budget (v1: 20 iterations, its learning curves were only taking off), the
#     critic's inner gradient clipped (v1: V_phi diverged to NaN during adaptation), test-time
#     step sizes scaled by the batch ratio 20 / 100 (alpha 0.1 -> 0.02, omega 0.05 -> 0.01) and a
#     KL trust region of 0.01 per update (TRPO's default; v1: each update moved the trained
#     policies far along their gradient and adaptation destroyed them). Selection only on a seen
#     task (seen-straight-clear, seed-0 v1 checkpoints); see the report.
tasks: urban
seeds: [0, 1, 2]
env: {backend: metadrive, obs_size: 64, frame_stack: 3}
sampler: {kind: process, num_workers: 2}
model: {channels: [16, 32, 32], hidden: 128}
inner: {alpha: 0.1, omega: 0.05, gamma: 0.99, n_step: 10, segment_steps: 100, steps: 1}
meta: {meta_batch: 4, iterations: 40, variant: second_order, beta: 0.0003}
pretrain: {tasks_per_iteration: 4}
adapt: {steps: 10000, steps_per_update: 20, lr: 0.02, critic_lr: 0.01, max_kl: 0.01,
        groups: [unseen, seen], tasks_per_group: 2, seen_tasks: 1}
run: {root: runs, checkpoint_every: 1}
