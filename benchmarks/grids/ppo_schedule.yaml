# The adaptation benchmark's grid for the step-size schedule (issue 23, 2026-12-21):
# the earlier choice (ppo2k-3e-5, constant), PPO at 1e-4 constant and linear, and two larger
# linearly decayed steps. Used with the shifted validation conditions of the drawn suite:
#   python benchmarks/adaptation.py --grid benchmarks/grids/ppo_schedule.yaml ...
# Every rule: Adam, 10 epochs, target KL 0.02; minibatches of 125 env steps.
ppo2k-3e-5: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.02}
ppo2k-1e-4: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.02}
ppo2k-1e-4-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.02, lr_schedule: linear}
ppo2k-3e-4-lin: {rule: ppo, steps_per_update: 2000, lr: 3.0e-4, critic_lr: 1.0e-3, epochs: 10, minibatches: 16, target_kl: 0.02, lr_schedule: linear}
ppo1k-1e-4-lin: {rule: ppo, steps_per_update: 1000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 8, target_kl: 0.02, lr_schedule: linear}
