# `adaptdrive demo` / `make demo` (adaptdrive/demo.py): the shipped agents (adaptdrive/zoo) on a condition
# they never trained on. Records the shown agent before adaptation, adapts Meta-RL, Pre-RL (the zoo's
# agents; one the zoo lacks is reported missing) and Rand-RL on it, records it after, writes demo.md and
# the run's report. The agents bring their observation, networks and env settings; this file sets the
# condition, the test-time rule and the seeds. Wall time: docs/benchmarks.md ("demo").
tasks: urban
# One stream per method and seed; the agents are the same checkpoint in every seed, Rand-RL a new random init.
seeds: [0, 1, 2]
demo:
  task: unseen-heavy-night
  meta_agent: zoo:meta-urban
  pre_agent: zoo:pre-urban
  show: [meta, pre]
sampler: {kind: process, num_workers: 2, inference: worker, learn_threads: 1}
# Today's test-time rule (the paper run's, configs/paper-embedded.yaml): the inner rule (SGD, alpha 0.1 /
# omega 0.05 on 256 transitions) scaled by the batch ratio 20 / 256, inside a KL trust region of 0.01 per
# update; GAE(0.95) with the zoo agents' discount 0.995.
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.995, segment_steps: 256}
adapt: {steps: 6000, steps_per_update: 20, lr: 0.0078, critic_lr: 0.0039, max_kl: 0.01,
        eval_at: [0, 100, 300], eval_episodes: 1}
run: {root: runs}
