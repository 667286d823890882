# `adaptdrive demo` / `make demo`: a small but real compare on the embedded default (MetaDrive,
# urban suite): meta-trains, pretrains on the same env-step budget, adapts Meta-RL, Pre-RL and
# Rand-RL on unseen and seen tasks, and writes the report. Sized for about 15 minutes on 2 cores.
tasks: urban
seeds: [0]
env: {backend: metadrive, obs_size: 64}
sampler: {kind: process, num_workers: 2}
inner: {segment_steps: 100, n_step: 10}
meta: {meta_batch: 2, iterations: 8}
adapt: {steps: 1500, steps_per_update: 20, tasks_per_group: 2, groups: [unseen, seen]}
run: {root: runs}
