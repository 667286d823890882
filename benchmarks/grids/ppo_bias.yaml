# Bias-only adaptation (adapt.params: bias; issue 23, 2026-12-24). Every full-network and head-only PPO
# rule left the unseen conditions flat within 10k-50k env steps (adaptation_nokl / _long / _head.json);
# on ice the car kept its ~27 km/h and left the road. Here the policy moves two numbers only, its
# pre-tanh action offsets (mu.bias: steering and throttle), the critic moves whole, so a policy gradient
# of a few thousand env steps is about two numbers, not ~0.1M. benchmarks/adapt_headroom.py measures
# what a throttle offset alone can buy on these conditions, no learning. The rules:
#   ppo2k-3e-5-nokl        the full-network 10k winner (adaptation_nokl.json), kept for reference
#   ppo2k-bias-1e-2        PPO on the offsets, 2,000-step batches, Adam 1e-2 (a PPO update moves the mean
#                          by at most ~0.2 sigma through the ratio clip, so about 0.05 per update)
#   ppo1k-bias-3e-2        the same on 1,000-step batches at 3e-2: twice the updates, larger steps
#   nn-adam250-bias-3e-3   the paper's NN controller (n-step TD actor-critic, eq. 5-8) with Adam on the
#                          offsets, 250-step batches (40 updates in 10k)
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-bias-1e-2: {rule: ppo, steps_per_update: 2000, lr: 1.0e-2, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, params: bias}
ppo1k-bias-3e-2: {rule: ppo, steps_per_update: 1000, lr: 3.0e-2, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0, params: bias}
nn-adam250-bias-3e-3: {rule: nn-controller, optimizer: adam, steps_per_update: 250, lr: 3.0e-3, critic_lr: 1.0e-4, params: bias}
