# `adaptdrive demo` / `make demo`: a small but real compare on the embedded default (MetaDrive,
# urban suite): meta-trains, pretrains on the same env-step budget, adapts Meta-RL, Pre-RL and
# Rand-RL on unseen and seen tasks, and writes the report. Measured 3 min 39 s on the 2-core machine
# once the venv exists (README, 2026-12-14; 4 min 40 s while other work shared the cores).
tasks: urban
seeds: [0]
env: {backend: metadrive, obs_size: 64}
sampler: {kind: process, num_workers: 2}
inner: {segment_steps: 100, n_step: 10}
meta: {meta_batch: 2, iterations: 8}
adapt: {steps: 1500, steps_per_update: 20, tasks_per_group: 2, groups: [unseen, seen]}
run: {root: runs}
