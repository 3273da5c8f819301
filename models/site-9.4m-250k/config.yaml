preset_name: critic-plan
preset:
  recipe: critic-plan
  description: 'site recipe: tuned rules, candidate critic, TD3 actor (BC + DAgger),
    TD3 critic'
  rule_episodes: 30
  critic_episodes: 60
  futures: 64
  rollout_horizon: 100
  terminal_price: 1.0
  horizons:
  - 25.0
  - 50.0
  - 100.0
  - 200.0
  span_horizons:
  - 100.0
  - 300.0
  life_levels:
  - 0.5
  scale_horizons: true
  critic_hidden: 128
  critic_steps: 4000
  margins:
  - 0.0
  - 0.01
  - 0.02
  net_arch:
  - 256
  - 256
  demo_episodes: 50
  dagger_rounds: 4
  dagger_episodes: 25
  grad_steps: 2500
  batch_size: 512
  learning_rate: 0.001
  acting_weight: 2.0
  acting_fraction: 0.2
  gamma: 0.9766519262714228
  value_episodes: 40
  value_explore: 0.3
  value_steps: 6000
  value_batch_size: 256
  value_learning_rate: 0.0003
  value_tau: 0.01
  value_margins:
  - 0.0
  - 0.05
  - 0.1
  - 0.25
  - 1000000000.0
  validation_episodes: 20
  workers: 2
site:
  cutterhead_diameter: 9.4
  track_spacing: 0.1
  cutter_life: 250000.0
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
  blocky_rate_scale: 1.0
  entry_minutes: 25.0
  cutter_change_minutes: 75.0
  cutter_price: null
