# The adaptation benchmark's grid for spending the 10k env steps differently (issue 23, 2026-12-21),
# after the paired runs showed no rule of ppo_schedule.yaml changing outcomes within 10k steps:
#   ppo2k-1e-4-lin   the winner of ppo_schedule.yaml (kept, so this selection stands alone)
#   ppo10k-1e-4      one PPO update on all 10,000 env steps (~25 episodes: the least noisy gradient)
#   ppo5k-1e-4-e20   two updates on 5,000 steps, 20 epochs, KL stop at 0.05 (moves further per update)
#   ppo2k-3e-4-warm  the critic alone for the first 4,000 steps, then 3e-4 with the linear decay
# Every rule: Adam, minibatches of 125 env steps. Use with --grid benchmarks/grids/ppo_batch.yaml.
ppo2k-1e-4-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.02, lr_schedule: linear}
ppo10k-1e-4: {rule: ppo, steps_per_update: 10000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 80, target_kl: 0.02}
ppo5k-1e-4-e20: {rule: ppo, steps_per_update: 5000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 20, minibatches: 40, target_kl: 0.05}
ppo2k-3e-4-warm: {rule: ppo, steps_per_update: 2000, lr: 3.0e-4, critic_lr: 1.0e-3, epochs: 10, minibatches: 16, target_kl: 0.02, critic_warmup_steps: 4000, lr_schedule: linear}
