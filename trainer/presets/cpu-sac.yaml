algorithm: SAC
description: "SAC on a [256, 256] network for 2 CPU cores"
timesteps: 100000
eval_every: 10000
eval_episodes: 5
net_arch: [256, 256]
activation: relu
learning_rate: 3.0e-04
gamma: 0.9766519262714228
buffer_size: 200000
batch_size: 256
learning_starts: 2000
ent_coef: auto
tau: 0.005
