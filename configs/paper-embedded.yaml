# v6 of the paper's protocol (issue 24): v5's run carried on to 20,000 adaptation env steps. v5
# (configs/paper-embedded-v5.yaml, benchmarks/results/paper-embedded-v5/) cut the 20k point to fit an early budget
# estimate; at the rates v5 measured it fits. Training and selection are v5's, taken over, not recomputed:
# `run.train_from` copies the finished meta-train / pretrain stages of every seed (checkpoints, training rows,
# compute, collapse verdicts) and the finished validation selection of benchmarks/runs/paper-embedded-v5 (its
# config trains and selects exactly as this one: checked key by key, adaptdrive/train_from.py), so v6 differs
# from v5 only in the adaptation: `adapt.steps` 20,000 and an evaluation point at 20k. Every stream is run again
# from 0 (a stream's adapted policy and optimizer were not kept at 10k); its first 10k steps repeat v5's
# protocol on the same scenarios, a second measurement of them.
# `python benchmarks/paper.py` runs it (`adaptdrive compare`) and writes benchmarks/results/paper-embedded-v6/
# (`--quick`: every part at toy scale, trained there, -v6-quick/). Resumable:
# `python benchmarks/paper.py --resume runs/paper-embedded-v6`.
# v5 is `--v5`, v4 (the regime of 2026-12-23) `--v4`, v3 (urban suite, the paper's 20-step rule) `--v3`.
#
# What it measures (v5's protocol; the training, the selection and their settings are v5's, see that file):
# per seed (3) Meta-RL in the parity regime, Pre-RL in the learning regime on the same 614,400 env steps and
# Rand-RL, on the `drawn` suite in the chosen regime (the ego history, gamma 0.999, the lane charge 2.0, the ends at
# 50). The selection (7 rules on 4 validation conditions, 10,000 env steps, from seed 0's checkpoints) chose
# `none` for Meta-RL, `ppo2k-3e-5-nokl` for Pre-RL (the tuned fine-tuning baseline) and `ppo2k-1e-4-nokl-lin` for
# Rand-RL; every seed adapts with them, frozen. One departure: Rand-RL's rule decays its step sizes linearly to 0
# at the adaptation budget, so at 20k it decays half as fast as it did in the 10k selection that chose it.
# Adaptation: 20,000 env steps per stream on 8 conditions of each group (unseen, sampled, heldout, seen) x 3 seeds
# x 3 methods = 288 streams; mean-action evaluation at 0, 1k, 2k, 5k, 10k and 20k env steps, one episode per
# stream and point on the stream's fixed scenario (24 per method, group and point). The claims' reward AUC is
# over the first 10,000 steps as in v5 (adaptdrive.report.AUC_STEPS); success is decided at every point.
#
# Budget (<= 8 h on the 2-core machine, at v5's measured rates, benchmarks/results/paper-embedded-v5/report.md):
#   training and selection   taken over from v5 (there 1.4 h: 1.0 h training, 0.4 h selection)      0 h here
#   adaptation 288 streams x 20k = 5.76M env steps at 689/s, with the evaluations                      2.3 h
#   with worker start-up, map generation and the report ~2.7 h wall here; v5 + v6 together ~4.3 h of compute.
#   Measured (2026-12-24, two sittings, 19:39-20:35 and 20:52-22:36 UTC): the adaptation 9,482 s (2.63 h) at
#   607 env steps/s with the six evaluation points, 2.7 h of wall time; v5 + v6 together ~5.2 h of compute.
# Still cut: the 50k point (288 x 30k more = 8.64M env steps, +3.5 h: over the bound with a second 20k pass, and
# the curves' question is whether 20k moves any method); the last 3 unseen conditions; a second evaluation
# episode per stream and point; seeds 3 and 4 (the goal of 5: +2 h of training and +1.5 h of adaptation).
tasks: drawn
seeds: [0, 1, 2]
# 500 generated maps per worker (about 1.5 GB each): half the seen pool, as the generalization benchmark
# (benchmarks/generalization.py: MAP_CACHE; the default 16 hits 2 % of the resets of a 1,000-map pool).
# 4 workers in all (2 for the streams, 2 for the evaluation envs): up to ~6 GB of maps besides the engines.
# the chosen regime's env: the ego history (env.state_history 4), the per-step lane charge at 2.0 and the ends at 50
env: {backend: metadrive, observation: state, state_history: 4, map_cache: 500,
      reward: {success: 50.0, collision: 50.0, off_road: 50.0, opposite_step: 2.0, sidewalk_step: 2.0}}
# learn_threads 2: the updates use both cores while the workers wait (Meta-RL's tasks side by side on two
# threads, gradients equal to one thread's to ~1e-6, tests/test_meta_gradient.py; 11.5 s instead of 13.3 s per
# iteration). The run of 2026-12-23 switched from 1 to 2 at Meta-RL seed 0's iteration 40.
sampler: {kind: process, num_workers: 2, inference: worker, learn_threads: 2}
# configs/learning.yaml's noise (sigma exp(-1.5) = 0.22), which the parity regime shares, at the chosen regime's
# discount 0.999 (a 1,000-step horizon, longer than a route); inner.alpha / omega: meta-parity-a001's inner step
# (0.1 threw the policy off the road after the inner step, benchmarks/results/learning_parity.json).
model: {mlp_hidden: [256, 256], init_log_std: -1.5}
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.999, alpha: 0.01, omega: 0.005, segment_steps: 256}
meta: {meta_batch: 8, iterations: 100000, env_step_budget: 614400, beta: 0.0003, critic_lr: 0.001,
       lr_schedule: linear, outer_steps: 10, outer_minibatches: 16, outer_minibatch_by: rows,
       variant: first_order, outer_readapt: pass, pre_update_weight: 1.0, critic: regress}
pretrain: {lr: 0.0003, critic_lr: 0.001, tasks_per_iteration: 8, segment_steps: 512, epochs: 10, minibatches: 16,
           clip_ratio: 0.2, lr_schedule: linear}
# steps_per_update / lr here are only the base the selection's rules replace (every rule key of every
# method comes from select/selection.json).
adapt: {steps: 20000, steps_per_update: 250, groups: [unseen, sampled, heldout, seen], tasks_per_group: 8,
        methods: [meta, pre, rand], eval_steps: [0, 1000, 2000, 5000, 10000, 20000], eval_episodes: 1,
        eval_stop: episode,
        select: {tasks: 4, seeds: [0], steps: 10000, eval_steps: [1000, 2000, 5000, 10000], eval_episodes: 2,
                 grid: {
                   none: {rule: none, steps_per_update: 2000},
                   nn-sgd250-a001: {rule: nn-controller, steps_per_update: 250, optimizer: sgd, lr: 0.01,
                                    critic_lr: 0.005},
                   nn-sgd250: {rule: nn-controller, steps_per_update: 250, optimizer: sgd, lr: 0.1, critic_lr: 0.05},
                   ppo2k-1e-4: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10,
                                minibatches: 16, target_kl: 0.02},
                   ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10,
                                     minibatches: 16, target_kl: 0.0},
                   ppo2k-1e-4-nokl-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10,
                                         minibatches: 16, target_kl: 0.0, lr_schedule: linear},
                   ppo2k-bias-1e-2: {rule: ppo, steps_per_update: 2000, lr: 1.0e-2, critic_lr: 1.0e-4, epochs: 10,
                                     minibatches: 16, target_kl: 0.0, params: bias}}}}
# train_from: relative to the working directory (the repository root); benchmarks/paper.py passes the absolute path
run: {root: runs, checkpoint_every: 5, eval_every: 50, eval_episodes: 1, eval_tasks: 4,
      train_from: benchmarks/runs/paper-embedded-v5}
