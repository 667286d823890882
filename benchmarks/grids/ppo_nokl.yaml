# The adaptation benchmark's grid without the tight KL stop (issue 23, 2026-12-21). The stream summaries
# of ppo_batch.yaml showed every rule at target_kl 0.02 stopped within its first minibatches (mean
# approximate KL 0.000-0.010 per update; 69-100 % of the updates cut short): at this policy's action
# noise (sigma ~0.22) one fresh-Adam step already moves the KL past 1.5 x 0.02, so each update was 1-2
# Adam steps, not 10 x 16. Pre-RL's own pretraining runs no KL stop. Here:
#   ppo2k-1e-4-lin       the winner of the earlier grids (KL stop 0.02), kept so this selection stands alone
#   ppo2k-3e-5-nokl      Pre-RL's own update, no KL stop, at 3e-5 (a tenth of its peak step)
#   ppo2k-1e-5-nokl      the same at 1e-5
#   ppo2k-1e-4-kl01-lin  a KL stop five times looser (0.1), with the linear decay
ppo2k-1e-4-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.02, lr_schedule: linear}
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-1e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 1.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-1e-4-kl01-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.1, lr_schedule: linear}
