# Written by the command below; rerun it to regenerate. Do not edit by hand.
command: python -m trainer train --site sites/10m-300k.yaml --out models --model-id
  site-10m-300k --quiet
created_at: '2026-12-21T17:17:57+00:00'
training_seeds:
  first: 0
  episodes: 30
site_config_is_default: false
best: urgency
rules:
  never_act:
    params: {}
    train_mean_reward: -924.9386
  replace_broken:
    params: {}
    train_mean_reward: 918.9198
  threshold:
    params:
      x: 0.0
      k: 40
      y: 0.55
    train_mean_reward: 982.9812
  threshold_move:
    params:
      x: 0.0
      k: 0
      y: 0.5
      move_min: 0.5
    train_mean_reward: 982.8258
  wear_forecast:
    params:
      x: 0.0
      horizon: 34.204
      y: 0.0
    train_mean_reward: 983.1502
  urgency:
    params:
      horizon: 28.504
      urgency: 8.0
      span_bonus: 15.0
    train_mean_reward: 984.2867
