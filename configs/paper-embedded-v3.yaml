# v3 of the paper's protocol on the embedded default (MetaDrive, urban suite), kept so that v3 reproduces
# (v4, on the drawn-scenario suite, is configs/paper-embedded.yaml): `python benchmarks/paper.py --v3`
# runs it (`adaptdrive compare`) and writes benchmarks/results/paper-embedded/. Resumable:
# `python benchmarks/paper.py --v3 --resume runs/paper-embedded`.
#
# The learning regime is the one the learning benchmark found to drive (configs/learning.yaml:
# state observation + MLP, MetaDrive's terminal rewards, GAE(0.95); benchmarks/results/learning.json),
# with the noise and discount its Meta-RL ran with (below), so that the comparison is between agents
# that drive:
#   - per seed: Meta-RL (MAML on all 8 seen tasks per iteration, 256 + 256 steps per task, 10 passes x 4
#     task-minibatches of outer Adam steps with the inner step re-run, as the learning benchmark's Meta-RL)
#     for 491,520 env steps; Pre-RL (PPO-style multi-task actor-critic, the learning benchmark's Pre-RL)
#     on the same env-step budget; Rand-RL.
#   - test-time adaptation, 10,000 env steps per task at 20 steps per update (500 updates, the paper's),
#     on 4 unseen, 4 sampled-unseen (a second distribution drawn by `adaptdrive tasks sample`, see the
#     suite) and 4 seen tasks, for Meta-RL, Pre-RL, Rand-RL and Pre-RL fine-tuned with Adam (pre-adam);
#     mean-action evaluation episodes after 0, 1, 10, 50, 100 and 500 updates on every stream.
# The test-time rule is not tuned on any evaluated task: the inner rule (SGD, alpha 0.1 / omega 0.05 on
# 256 transitions per task) scaled by the batch ratio 20 / 256 (alpha 0.0078, omega 0.0039) with TRPO's
# default trust region of 0.01 per update for Meta-RL, Pre-RL and Rand-RL; pre-adam uses Adam at
# Pre-RL's own step sizes (3e-4 / 1e-3) inside the same trust region.
# Meta-training does not run the test-time procedure (500 steps of 20 transitions): a second-order
# meta-gradient through 500 inner steps is out of reach here; it meta-trains one inner step on 256
# transitions, and the test-time step is that step scaled to 20 transitions (see docs/results.md, v3).
tasks: urban
seeds: [0, 1, 2]
env: {backend: metadrive, observation: state, reward: {success: 10.0, collision: 5.0, off_road: 5.0}}
sampler: {kind: process, num_workers: 2, inference: worker, learn_threads: 2}
# Initial action noise sigma = exp(-1) = 0.37 and gamma 0.99, the values the learning benchmark's Meta-RL ran
# with (0.25 mean-action success after one inner step at 504k steps); Pre-RL's own best, sigma 0.22 with
# gamma 0.995, made Meta-RL collapse here: a first v3 start reached a pre-update segment return of -88
# (every episode off road) by iteration 21 with the inner gradient norm down to 0.16 (runs/paper-embedded-
# sigma022-collapsed, killed at iteration ~30). Pre-RL at 0.37 / 0.99: 0.50 at 512k, 0.62 at 1M steps
# (benchmarks/results/learning.json, pre-std037).
model: {mlp_hidden: [256, 256], init_log_std: -1.0}
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.99, alpha: 0.1, omega: 0.05, segment_steps: 256}
meta: {meta_batch: 8, iterations: 100000, env_step_budget: 491520, beta: 0.001, outer_steps: 10,
       outer_minibatches: 4}
pretrain: {lr: 0.0003, critic_lr: 0.001, tasks_per_iteration: 8, segment_steps: 512, epochs: 10, minibatches: 16,
           clip_ratio: 0.2, lr_schedule: linear}
adapt: {steps: 10000, steps_per_update: 20, lr: 0.0078, critic_lr: 0.0039, max_kl: 0.01,
        groups: [unseen, sampled, seen], tasks_per_group: 4, methods: [meta, pre, pre-adam, rand],
        eval_at: [0, 1, 10, 50, 100, 500], eval_episodes: 1}
run: {root: runs, checkpoint_every: 5, eval_every: 25, eval_episodes: 1}
