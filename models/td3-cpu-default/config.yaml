preset_name: cpu-td3
preset:
  algorithm: TD3
  description: 'Table B1 on a [64, 64] network, 1 gradient step per step: 2 CPU cores,
    < 1 hour'
  timesteps: 100000
  eval_every: 10000
  eval_episodes: 5
  net_arch:
  - 64
  - 64
  critic_arch:
  - 64
  - 64
  activation: tanh
  learning_rate: 0.0003
  lr_schedule: linear
  gamma: 0.9766519262714228
  action_noise: normal
  action_noise_sigma: 0.1
  buffer_size: 200000
  learning_starts: 2000
  batch_size: 200
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  policy_delay: 2
  target_policy_noise: 0.09564547952520154
  target_noise_clip: 0.42580299347844197
  ent_coef: null
  target_update_interval: null
  n_steps: null
  n_epochs: null
  gae_lambda: null
  clip_range: null
  vf_coef: null
  max_grad_norm: null
site:
  cutterhead_diameter: 8.0
  track_spacing: 0.1
  cutter_life: 400000.0
  stroke_length: 1.8
  strokes_per_episode: 1000
  jv_low: 0.0
  jv_high: 22.0
  ucs_center: 80.0
  ucs_range: 30.0
  good_cutter_threshold: 0.85
  alpha: 0.1
  beta: 0.65
  gamma: 0.1
  delta: 0.15
  check_bearing_failure: true
  bearing_failure_penalty: 0.0
  bearing_check_mode: paper
  blocky_max_cutters: 3
