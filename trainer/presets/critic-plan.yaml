# The site recipe, the default of `python -m trainer train`: the site's rules tuned on training
# seeds, a critic over candidate plans regressed on rollout advantages, the critic's policy
# distilled into a TD3 actor in the paper's encoding (BC + DAgger), the TD3 critic trained for that
# actor. On the default site it remakes critic-plan-0 (models/README.md); on other sites it fits
# the 2 CPU cores in under 30 minutes (docs/trainer.md). Every field is described in
# trainer/recipe/preset.py; `--set KEY=VALUE` overrides any of them.
recipe: critic-plan
description: "site recipe: tuned rules, candidate critic, TD3 actor (BC + DAgger), TD3 critic"
rule_episodes: 30
critic_episodes: 60
futures: 64
rollout_horizon: 100
terminal_price: 1.0
horizons: [25, 50, 100, 200]
span_horizons: [100, 300]
life_levels: [0.5]
scale_horizons: true
critic_hidden: 128
critic_steps: 4000
margins: [0.0, 0.01, 0.02]
net_arch: [256, 256]
demo_episodes: 50
dagger_rounds: 4
dagger_episodes: 25
grad_steps: 2500
batch_size: 512
learning_rate: 1.0e-3
acting_weight: 2.0
acting_fraction: 0.2
teacher: critic
planner_futures: 512
planner_ground: true
gamma: 0.9766519262714228
value_episodes: 40
value_explore: 0.3
value_steps: 6000
value_batch_size: 256
value_learning_rate: 3.0e-4
value_tau: 0.01
value_margins: [0.0, 0.05, 0.1, 0.25, 1.0e9]
validation_episodes: 20
workers: 2
