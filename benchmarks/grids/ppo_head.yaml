# Head-only fine-tuning (adapt.params: head; issue 23, 2026-12-22). Every full-network PPO rule of the
# 10k grids either moved this driver too little to change an outcome (<= 1e-4: < 0.01 approximate KL
# per update) or made it worse (3e-4). ANIL (Raghu et al. 2020) found fast adaptation to be mostly the
# head's: here only the output layers (policy mu and log_std, the value head) move, ~0.5k parameters
# instead of ~0.1M per network, at Pre-RL's peak step size and above:
#   ppo2k-3e-5-nokl        the 10k selection's winner (adaptation_nokl.json), full network, kept for reference
#   ppo2k-head-3e-4-nokl   head only at Pre-RL's peak step (3e-4 / 1e-3), no KL stop
#   ppo2k-head-1e-3-nokl   head only at 1e-3 / 3e-3
ppo2k-3e-5-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-5, critic_lr: 1.0e-4, epochs: 10, minibatches: 16, target_kl: 0.0}
ppo2k-head-3e-4-nokl: {rule: ppo, steps_per_update: 2000, lr: 3.0e-4, critic_lr: 1.0e-3, epochs: 10, minibatches: 16, target_kl: 0.0, params: head}
ppo2k-head-1e-3-nokl: {rule: ppo, steps_per_update: 2000, lr: 1.0e-3, critic_lr: 3.0e-3, epochs: 10, minibatches: 16, target_kl: 0.0, params: head}
