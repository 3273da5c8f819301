# Table B1's settings on a network that trains on 2 shared CPU cores: [64, 64] tanh, one
# gradient step per env step, a little exploration noise. [256, 256] ran at only 14-28 env
# steps/s on the shared cores (about 30k steps in 40 minutes) and makes a 6 MB checkpoint;
# [64, 64] costs a quarter of that per step and its checkpoint is about 1.4 MB.
algorithm: TD3
description: "Table B1 on a [64, 64] network, 1 gradient step per step: 2 CPU cores, < 1 hour"
timesteps: 100000
eval_every: 10000
eval_episodes: 5
net_arch: [64, 64]
critic_arch: [64, 64]
activation: tanh
learning_rate: 3.0e-04
lr_schedule: linear
gamma: 0.9766519262714228
action_noise: normal
action_noise_sigma: 0.1
buffer_size: 200000
batch_size: 200
gradient_steps: 1
train_freq: 1
learning_starts: 2000
policy_delay: 2
target_noise_clip: 0.42580299347844197
target_policy_noise: 0.09564547952520154
tau: 0.005
