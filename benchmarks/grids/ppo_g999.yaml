# The adaptation grid on the history + gamma-0.999 driver (issue 23, 2026-12-24). On zoo:pre-drawn (gamma 0.995)
# no rule improved the unseen conditions, and the diagnosis was the objective: at 0.995 the discounted
# return prefers the fast driver that leaves the road (adapt_headroom_reward.json), so a rule that climbs
# it keeps the speed. pre-hist4-g999-500k learned at gamma 0.999 (run with --set inner.gamma=0.999, so the
# critic's targets are the ones it was trained on). Do the same rules move this driver?
#   ppo2k-3e-5-nokl       the full-network 10k winner on zoo:pre-drawn (adaptation_nokl.json)
#   ppo2k-1e-4-nokl-lin   a third of Pre-RL's peak step, no KL stop, linear decay to 0 at the budget
#   ppo2k-bias-1e-2       PPO on the action offsets only (mu.bias), the critic whole (ppo_bias.yaml)
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-1e-4-nokl-lin: {rule: ppo, steps_per_update: 2000, lr: 1.0e-4, critic_lr: 3.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, lr_schedule: linear}
ppo2k-bias-1e-2: {rule: ppo, steps_per_update: 2000, lr: 1.0e-2, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, params: bias}
