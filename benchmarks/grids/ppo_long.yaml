# The adaptation benchmark's grid for a 50,000-step budget (issue 23, 2026-12-22). Every 10k-step grid
# left the paired unseen curve flat (adaptation_fixed / _nokl.json): without the KL stop, Pre-RL's own
# update at 3e-5 moved its policy by < 0.01 approximate KL per update, five updates in 10k steps, about
# two and a half of its pretraining iterations. Here the budget is five times longer and the step sizes
# go up to Pre-RL's peak, with a linear decay to 0 at 50k (the schedule its pretraining ends with):
#   ppo2k-3e-5-nokl       the 10k selection's winner (adaptation_nokl.json), unchanged
#   ppo2k-1e-4-nokl-lin   a third of Pre-RL's peak step, no KL stop, linear decay
#   ppo5k-3e-4-nokl-lin   Pre-RL's pretraining update itself (its peak step sizes, ~4k-step batches,
#                         10 epochs x 16 minibatches, no KL stop), restarted on the one condition
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-1e-4-nokl-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, lr_schedule: linear}
ppo5k-3e-4-nokl-lin: {rule: ppo, steps_per_update: 5000, lr: 3.0e-4, critic_lr: 1.0e-3, epochs: 10, minibatches: 16, target_kl: 0.0, lr_schedule: linear}
