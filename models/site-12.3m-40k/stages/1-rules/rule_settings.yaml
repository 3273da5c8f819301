# Written by the command below; rerun it to regenerate. Do not edit by hand.
command: python -m trainer train --site sites/12.3m-40k.yaml --out models --model-id
  site-12.3m-40k --quiet
created_at: '2026-12-21T17:36:36+00:00'
training_seeds:
  first: 0
  episodes: 30
site_config_is_default: false
best: urgency
rules:
  never_act:
    params: {}
    train_mean_reward: -988.9591
  replace_broken:
    params: {}
    train_mean_reward: 779.0675
  threshold:
    params:
      x: 0.0
      k: 40
      y: 0.5
    train_mean_reward: 920.34
  threshold_move:
    params:
      x: 0.0
      k: 0
      y: 0.5
      move_min: 0.5
    train_mean_reward: 920.34
  wear_forecast:
    params:
      x: 0.0
      horizon: 6.892
      y: 0.0
    train_mean_reward: 920.846
  urgency:
    params:
      horizon: 2.872
      urgency: 2.0
      span_bonus: 0.0
    train_mean_reward: 923.0175
