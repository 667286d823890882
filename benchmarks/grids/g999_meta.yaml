# The adaptation grid of benchmarks/grids/ppo_g999.yaml with Meta-RL's own test-time step beside it (issue 23,
# 2026-12-24): meta-hist4-g999-500k (benchmarks/generalization.py, Meta-RL at parity on the history at gamma 0.999)
# is meta-trained with the NN controller's inner step at alpha 0.01 / omega 0.005 on 256-step segments; a grid
# without that step would not test what it learned to do. benchmarks/adaptation.py adds `none` (no update).
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-1e-4-nokl-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, lr_schedule: linear}
ppo2k-bias-1e-2: {rule: ppo, steps_per_update: 2000, lr: 1.0e-2, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, params: bias}
nn-sgd250-a001: {rule: nn-controller, steps_per_update: 250, optimizer: sgd, lr: 0.01, critic_lr: 0.005}
