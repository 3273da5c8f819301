algorithm: PPO
description: "PPO on a [256, 256] network for 2 CPU cores"
timesteps: 200000
eval_every: 20000
eval_episodes: 5
net_arch: [256, 256]
activation: tanh
learning_rate: 3.0e-04
gamma: 0.99
n_steps: 2048
batch_size: 64
n_epochs: 10
gae_lambda: 0.95
clip_range: 0.2
ent_coef: 0.0
