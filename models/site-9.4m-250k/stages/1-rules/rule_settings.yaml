# Written by the command below; rerun it to regenerate. Do not edit by hand.
command: python -m trainer train --site sites/9.4m-250k.yaml --out models --model-id
  site-9.4m-250k --quiet
created_at: '2026-12-21T17:47:32+00:00'
training_seeds:
  first: 0
  episodes: 30
site_config_is_default: false
best: urgency
rules:
  never_act:
    params: {}
    train_mean_reward: -929.6589
  replace_broken:
    params: {}
    train_mean_reward: 917.6211
  threshold:
    params:
      x: 0.0
      k: 0
      y: 0.55
    train_mean_reward: 982.1989
  threshold_move:
    params:
      x: 0.0
      k: 0
      y: 0.5
      move_min: 0.5
    train_mean_reward: 982.1155
  wear_forecast:
    params:
      x: 0.0
      horizon: 31.528
      y: 0.0
    train_mean_reward: 982.5214
  urgency:
    params:
      horizon: 26.274
      urgency: 6.0
      span_bonus: 15.0
    train_mean_reward: 983.5213
