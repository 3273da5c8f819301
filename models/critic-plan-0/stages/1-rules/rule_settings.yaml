# Written by the command below; rerun it to regenerate. Do not edit by hand.
command: python -m trainer train --out models --model-id critic-plan-0 --quiet
created_at: '2026-12-21T16:23:58+00:00'
training_seeds:
  first: 0
  episodes: 30
site_config_is_default: true
best: urgency
rules:
  never_act:
    params: {}
    train_mean_reward: -898.2382
  replace_broken:
    params: {}
    train_mean_reward: 953.5492
  threshold:
    params:
      x: 0.0
      k: 40
      y: 0.5
    train_mean_reward: 986.4664
  threshold_move:
    params:
      x: 0.0
      k: 0
      y: 0.5
      move_min: 0.5
    train_mean_reward: 986.4664
  wear_forecast:
    params:
      x: 0.0
      horizon: 60
      y: 0.0
    train_mean_reward: 986.6475
  urgency:
    params:
      horizon: 50.0
      urgency: 4.0
      span_bonus: 25.0
    train_mean_reward: 987.565
