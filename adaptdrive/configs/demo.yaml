# `adaptdrive demo` / `make demo` (adaptdrive/demo.py): the shipped agents (adaptdrive/zoo) on a condition
# they never trained on. Records the shown agent before adaptation, adapts Meta-RL, Pre-RL (the zoo's
# agents; one the zoo lacks is reported missing) and Rand-RL on it, records it after, writes demo.md and
# the run's report. The agents bring their observation, networks and env settings; this file sets the
# condition, the test-time rule (selected on validation tasks, below) and the seeds. Wall time:
# docs/benchmarks.md ("demo").
tasks: urban
# One stream per method and seed; the agents are the same checkpoint in every seed, Rand-RL a new random init.
seeds: [0, 1, 2]
demo:
  task: unseen-heavy-night
  meta_agent: zoo:meta-urban
  pre_agent: zoo:pre-urban
  # whose episodes the GIF shows: Pre-RL, the agent the shipped rule was selected for (Meta-RL was not
  # scored by that selection); --set demo.show=[meta] shows Meta-RL
  show: [pre, meta]
sampler: {kind: process, num_workers: 2, inference: worker, learn_threads: 1}
# The test-time rule: the one the rule selection chose, on the urban suite's validation tasks only (never the
# unseen task below), for both Pre-RL and Rand-RL: `ppo2k-1e-4`, PPO on 2,000-step batches, lr 1e-4,
# critic_lr 3e-4, 10 epochs x 16 minibatches, clip 0.2, target_kl 0.02, a fresh Adam. Its record, with the
# grid and the scores: benchmarks/results/adaptation_selection.json (`chosen.pre.rule`), from
# `python benchmarks/adaptation.py --pre zoo:pre-urban --steps 10000 --episodes 4 --root runs/adaptation`
# (2026-12-20). The keys are written here (not adapt.selection) so the demo runs the same from a clone or a
# pip-installed package. Meta-RL, when the zoo has it, gets the same rule (the selection did not score it).
# GAE(0.95) with the zoo agents' discount 0.995. 6,000 env steps = 3 updates; mean-action evaluations at
# env steps 0 (zero-shot), 2,000, 4,000 and 6,000 (adapt.eval_steps). The paper run's rule instead
# (configs/paper-embedded-v3.yaml; the demo's rule before 2026-12-20): --set adapt.rule=nn-controller
# --set adapt.steps_per_update=20 --set adapt.lr=0.0078 --set adapt.critic_lr=0.0039 --set adapt.max_kl=0.01
# (and adapt.target_kl=0, adapt.eval_steps=[] with adapt.eval_at=[0,100,300] to evaluate after updates).
inner: {advantage: gae, gae_lambda: 0.95, gamma: 0.995, segment_steps: 256}
adapt: {steps: 6000, rule: ppo, steps_per_update: 2000, optimizer: sgd, lr: 0.0001, critic_lr: 0.0003, max_kl: 0.0,
        epochs: 10, minibatches: 16, clip_ratio: 0.2, target_kl: 0.02, critic_warmup_steps: 0,
        optimizer_state: fresh,
        eval_steps: [0, 2000, 4000, 6000], eval_episodes: 1}
run: {root: runs}
