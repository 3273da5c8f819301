algorithm: A2C
description: "A2C on a [256, 256] network for 2 CPU cores"
timesteps: 200000
eval_every: 20000
eval_episodes: 5
net_arch: [256, 256]
activation: tanh
learning_rate: 7.0e-04
gamma: 0.99
n_steps: 5
gae_lambda: 1.0
ent_coef: 0.0
