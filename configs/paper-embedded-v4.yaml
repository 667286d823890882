# v4 of the paper's protocol: the two claims on drawn scenarios (issue 24), in the regime of 2026-12-23 (no ego
# history, gamma 0.995, MetaDrive's reward ends). Kept for the record of the run in benchmarks/runs/paper-embedded-v4/
# (paused at seed 1's Pre-RL); v5 (configs/paper-embedded.yaml) is the same protocol in the regime the generalization
# benchmark chose. `python benchmarks/paper.py --v4` runs it (`adaptdrive compare`) and writes
# benchmarks/results/paper-embedded-v4/ (`--quick`: -v4-quick/). Resumable: `python benchmarks/paper.py --resume
# runs/paper-embedded-v4` (a resumed run reads its own saved config.yaml).
# v3 (urban suite, the paper's 20-step rule) is configs/paper-embedded-v3.yaml (`benchmarks/paper.py --v3`).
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
#   - Rand-RL (a random initialisation).
# After the first seed's training the selection (adapt.select) runs a grid of 7 rules -- the default grid
# (adaptdrive.selection.DEFAULT_GRID, 6 rules: the NN controller at v3's inner step, and PPO fine-tuning at
# 3e-5 to 3e-4 on 2,000-step batches, with a critic warm-up, a KL anchor, no KL stop, or on the output
# layers only -- the last two replaced ppo1k-3e-4 and ppo2k-3e-5 on 2026-12-23, after the adaptation
# benchmark measured them on the drawn suite's validation conditions, docs/adaptation.md) and `nn-sgd250-a001`,
# the inner step this Meta-RL is meta-trained with (SGD, alpha 0.01 / omega 0.005, on 250 instead of 256
# steps so every batch size shares the divisor 250) -- for every method on the first 4 validation conditions only
# (slippery, mist, heavier, showers: each one shift beyond the seen ranges, maps 30000-30999), 10,000 env steps, mean-action success at 1k, 2k, 5k, 10k, 2 episodes per point, and
# writes runs/paper-embedded-v4/select/selection.json. Every seed
# then adapts each method with the rule chosen for it, frozen. One selection from seed 0's checkpoints,
# not one per seed: 0.8 h instead of 2.4 h. **Pre-RL with its selected rule is the tuned fine-tuning
# baseline** (the grid's PPO rules are Pre-RL's own update, fine-tuning its policy on the new condition).
# Adaptation: 10,000 env steps per stream on 8 conditions of each group -- unseen (the first 8 of the 11
# listed, maps 20000-20999), sampled (the drawn second unseen distribution, maps 40000-40999), heldout
# (seen-range conditions on maps 10000-10999) and seen -- x 3 seeds x 3 methods; mean-action evaluation at
# 0, 1k, 2k, 5k and 10k env steps.
#
# Evaluation episodes: ONE per stream and point, so >= 20 per (method, group, point) pooled over its
# 8 conditions x 3 seeds = 24 streams, each on its own drawn scenario, and the same one at every point
# of the stream (adapt.eval_scenarios: fixed, the default since 2026-12-21: its map drawn once per seed
# and condition, the same for every method), so each point's gain is paired on the same map. 20 per stream would cost 20x the evaluation below (15M env steps, ~9 h): it does
# not fit. The intervals are over (task, seed) pairs, each pair's value at a point its one episode.
# adapt.eval_stop: episode -- an evaluation round stops when its episodes end (~1.3x the ~380-step mean
# length for a round of 2 envs, rounded up to 64-step chunks: ~530 env steps per episode) instead of
# running the drawn suite's 1,600-step horizon cap (3x the cost).
#
# Budget: the issue's bound is <= 8 h wall on the 2-core machine; this run needs about 9 h. Planned with
# Meta-RL at parity at 300-350 env steps/s (the learning benchmark on urban); measured in the run of
# 2026-12-23 on drawn: Meta-RL seed 0 4,230 s for 614,400 env steps (145/s in all: per 4,096-step
# iteration 12.8 s of sampling and 11.5 s of outer steps with sampler.learn_threads 2, 13.3 s with 1),
# Pre-RL ~335/s (9.7 s of sampling, 2.7 s of updates per iteration), an adaptation stream ~400, mean-action
# evaluation about the training rate (~450).
#   training   3 seeds x 614,400 x (Meta-RL at 145/s + Pre-RL at 335/s)               5.1 h
#   training evaluations (run.eval_every 50: 3 per run, 4 seen tasks, 1 episode)       0.18M steps  0.1 h
#   selection  3 methods x 7 rules x 4 conditions x 1 seed x 10k = 0.84M at 400/s      0.6 h
#              + 84 streams x 4 points x 2 episodes x ~530 = 0.36M at 450/s           0.2 h
#   adaptation 3 methods x 4 groups x 8 conditions x 3 seeds = 288 streams x 10k
#              = 2.88M at 400/s                                                        2.0 h
#   evaluation 288 streams x 5 points x 1 episode x ~530 = 0.76M at 450/s              0.5 h
#   total ~8.5 h plus worker start-up and map generation: ~9 h, resumable across sessions
#   (benchmarks/runs/paper-embedded-v4/, docs/results.md). Meta-RL's outer steps run each task's small
#   graph apart (8 tasks of a few dozen rows each per step, 4x Pre-RL's update cost for the same 160 Adam steps): batching
#   the tasks is the way under 8 h, not fewer steps.
# Cut to fit, and why:
#   - the 20k and 50k evaluation points: each 10k more adaptation per stream is 2.88M env steps (+2 h)
#     on every group (adapt.steps is one length for all groups), so the curves stop at 10k, the AUC window;
#   - unseen-twitchy, unseen-light-fast and unseen-night-rain-slippery (the last 3 of the 11): 8 per group
#     (adapt.tasks_per_group); 11 per group would add 108 streams (+0.9 h with their evaluation);
#   - the training budget: 614,400 env steps per method and seed, not the 1.5M at which Pre-RL reached
#     0.67 [0.57, 0.75] held-out success on this suite (benchmarks/results/generalization.json; 0.46 at its
#     500k point): this budget does NOT reach the 0.9 held-out target, and the comparison is between
#     drivers that finish roughly half of their routes before adaptation;
#   - one selection (seed 0's checkpoints, 1 selection seed, 4 validation conditions), not one per seed;
#   - a second evaluation episode per stream and point (+0.5 h).
tasks: drawn
seeds: [0, 1, 2]
# 500 generated maps per worker (about 1.5 GB each): half the seen pool, as the generalization benchmark
# (benchmarks/generalization.py: MAP_CACHE; the default 16 hits 2 % of the resets of a 1,000-map pool).
# 4 workers in all (2 for the streams, 2 for the evaluation envs): up to ~6 GB of maps besides the engines.
env: {backend: metadrive, observation: state, reward: {success: 10.0, collision: 5.0, off_road: 5.0}, map_cache: 500}
# learn_threads 2: the updates use both cores while the workers wait (Meta-RL's tasks side by side on two
# threads, gradients equal to one thread's to ~1e-6, tests/test_meta_gradient.py; 11.5 s instead of 13.3 s per
# iteration). The run of 2026-12-23 switched from 1 to 2 at Meta-RL seed 0's iteration 40.
sampler: {kind: process, num_workers: 2, inference: worker, learn_threads: 2}
# configs/learning.yaml's noise and discount (sigma exp(-1.5) = 0.22, gamma 0.995), which the parity
# regime shares; inner.alpha / omega: meta-parity-a001's inner step (0.1 threw the policy off the road
# after the inner step, benchmarks/results/learning_parity.json).
model: {mlp_hidden: [256, 256], init_log_std: -1.5}
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.995, alpha: 0.01, omega: 0.005, segment_steps: 256}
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
                   nn-sgd250: {rule: nn-controller, steps_per_update: 250, optimizer: sgd, lr: 0.1, critic_lr: 0.05},
                   ppo2k-1e-4: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10,
                                minibatches: 16, target_kl: 0.02},
                   ppo2k-3e-4-warm: {rule: ppo, steps_per_update: 2000, lr: 3.0e-4, critic_lr: 1.0e-3, epochs: 10,
                                     minibatches: 16, target_kl: 0.02, critic_warmup_steps: 2000},
                   ppo2k-1e-4-anchor: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10,
                                       minibatches: 16, target_kl: 0.02, anchor_kl: 0.02},
                   ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10,
                                     minibatches: 16, target_kl: 0.0},
                   ppo2k-head-3e-4-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-4, critic_lr: 1.0e-3,
                                          epochs: 10, minibatches: 16, target_kl: 0.0, params: head},
                   nn-sgd250-a001: {rule: nn-controller, steps_per_update: 250, optimizer: sgd, lr: 0.01,
                                    critic_lr: 0.005}}}}
run: {root: runs, checkpoint_every: 5, eval_every: 50, eval_episodes: 1, eval_tasks: 4}
