# v5 of the paper's protocol: the two claims on drawn scenarios (issue 24), in the regime the generalization
# benchmark chose on validation (benchmarks/generalization.py `pre-hist4-g999-lane2-ends50-500k`, docs/results.md):
# the state with the ego entries of the 4 previous steps, gamma 0.999, a per-step lane charge of 2.0 and the ends
# (success, collision, off road) priced at 50. `python benchmarks/paper.py --v5` runs it (`adaptdrive compare`) and writes
# benchmarks/results/paper-embedded-v5/ (`--v5 --quick`: every part at toy scale, -v5-quick/); v6
# (configs/paper-embedded.yaml) carries this run on to 20k adaptation env steps from its training and selection. Resumable:
# `python benchmarks/paper.py --resume runs/paper-embedded-v5`.
# v4 (the same protocol in the regime of 2026-12-23) is configs/paper-embedded-v4.yaml (`--v4`); v3 (urban suite,
# the paper's 20-step rule) is configs/paper-embedded-v3.yaml (`--v3`).
#
# What it measures. The `drawn` suite (adaptdrive/suites/drawn.yaml): a task is a driving condition and
# every episode draws its map from the condition's pool. Per seed (3):
#   - Meta-RL in the parity regime (benchmarks/learning.py `meta-parity-a001`: first-order MAML on 8 of
#     the 200 seen conditions per iteration, 8 x (256 + 256) = 4,096 env steps, 10 passes x 16 row
#     minibatches = Pre-RL's 160 outer Adam steps per iteration at Pre-RL's step sizes with linear decay,
#     the pre-update data in the outer loss, a regressed critic, inner step alpha 0.01 / omega 0.005) for
#     614,400 env steps (150 iterations);
#   - Pre-RL in the learning regime (configs/learning.yaml: PPO-style multi-task actor-critic, 8 tasks x
#     512 steps per update, 10 epochs x 16 minibatches, linear decay) on the same env-step budget;
#   - Rand-RL (a random initialisation);
#   all three on the chosen regime's observation, reward and discount (below). At 500k env steps with the step
#   sizes decayed to 0 this Pre-RL reached held-out success 0.86 / 0.83 (seeds 0 / 1) and unseen 0.76 / 0.68
#   (benchmarks/results/generalization.json); Meta-RL at parity on the history and gamma 0.999 (without the two
#   reward changes) 0.75 held-out after its inner step.
# After the first seed's training the selection (adapt.select) runs a grid of 7 entries for every method on the
# first 4 validation conditions only (slippery, mist, heavier, showers: each one shift beyond the seen ranges,
# maps 30000-30999), 10,000 env steps, mean-action success at 1k, 2k, 5k, 10k, 2 episodes per point, and writes
# runs/paper-embedded-v5/select/selection.json:
#   none                   no update (rule none): on the drawn suite not adapting beat every gradient rule on
#                          validation for the history + gamma-0.999 driver (benchmarks/results/adaptation_g999_none.json),
#                          so a selection must be able to choose it (do no harm);
#   nn-sgd250-a001         the inner step this Meta-RL is meta-trained with (SGD, alpha 0.01 / omega 0.005, 250 steps);
#   nn-sgd250              the NN controller at v3's inner step (alpha 0.1 / omega 0.05);
#   ppo2k-1e-4             Pre-RL's own update at a third of its peak step, KL stop 0.02 (the default grid's);
#   ppo2k-3e-5-nokl        the full-network 10k winner on zoo:pre-drawn (adaptation_nokl.json);
#   ppo2k-1e-4-nokl-lin    no KL stop, linear decay to 0 at the budget (adaptation_g999.json's selection);
#   ppo2k-bias-1e-2        PPO on the action offsets only (mu.bias), the critic whole (benchmarks/grids/ppo_g999.yaml).
# Every seed then adapts each method with the rule chosen for it, frozen. One selection from seed 0's checkpoints,
# not one per seed. **Pre-RL with its selected rule is the tuned fine-tuning baseline** (the grid's PPO rules are
# Pre-RL's own update, fine-tuning its policy on the new condition; `none` is the zero-shot policy).
# Adaptation: 10,000 env steps per stream on 8 conditions of each group -- unseen (the first 8 of the 11
# listed, maps 20000-20999), sampled (the drawn second unseen distribution, maps 40000-40999), heldout
# (seen-range conditions on maps 10000-10999) and seen -- x 3 seeds x 3 methods; mean-action evaluation at
# 0, 1k, 2k, 5k and 10k env steps.
#
# Evaluation episodes: ONE per stream and point, so >= 20 per (method, group, point) pooled over its
# 8 conditions x 3 seeds = 24 streams, each on its own drawn scenario, and the same one at every point
# of the stream (adapt.eval_scenarios: fixed: its map drawn once per seed and condition, the same for every
# method), so each point's gain is paired on the same map. The intervals are over (task, seed) pairs.
# adapt.eval_stop: episode -- an evaluation round stops when its episodes end instead of running the drawn
# suite's 1,600-step horizon cap.
#
# Budget: the issue's bound is <= 8 h wall on the 2-core machine. The first estimate (6.5 h) used rates measured with
# another run beside it (Meta-RL 287 env steps/s, Pre-RL 878/s). Measured by the full run alone (2026-12-24, report's
# Compute table, benchmarks/results/paper-embedded-v5/report.md):
#   training   3 seeds x 614,400: Meta-RL 36 min (848 env steps/s), Pre-RL 26 min (1,184/s)          1.0 h
#   selection  3 methods x 7 entries x 4 conditions x 10k = 0.84M, with its evaluations             0.4 h
#   adaptation 288 streams x 10k = 2.88M (689/s), with the evaluations at 0, 1k, 2k, 5k, 10k       1.2 h
#   total 2.6 h of compute phases, ~3.2 h wall with worker start-up, map generation and the report; resumable.
# Cut to fit, and why (as v4):
#   - the 20k and 50k evaluation points: each 10k more adaptation per stream is 2.88M env steps (+1.2 h at 689/s);
#   - unseen-twitchy, unseen-light-fast and unseen-night-rain-slippery (the last 3 of the 11): 8 per group;
#   - one selection (seed 0's checkpoints, 1 selection seed, 4 validation conditions), not one per seed;
#   - a second evaluation episode per stream and point (+0.5 h).
#   The training budget, 614,400 env steps, is where the chosen regime's 500k screens ended (held-out 0.86 / 0.83),
#   not the 0.9 held-out target, which no run has reached yet (the 3M run: docs/results.md).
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
adapt: {steps: 10000, steps_per_update: 250, groups: [unseen, sampled, heldout, seen], tasks_per_group: 8,
        methods: [meta, pre, rand], eval_steps: [0, 1000, 2000, 5000, 10000], eval_episodes: 1,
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
run: {root: runs, checkpoint_every: 5, eval_every: 50, eval_episodes: 1, eval_tasks: 4}
