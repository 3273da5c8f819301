"""The site recipe's tiny settings for tests: a few episodes, futures and gradient steps, so a
whole `python -m trainer train --site` run on a 5-cutter site takes seconds."""

TINY_RECIPE = [
    "rule_episodes=2", "critic_episodes=3", "futures=4", "rollout_horizon=10",
    "critic_steps=30", "critic_hidden=8", "net_arch=[16]", "demo_episodes=2", "dagger_rounds=1",
    "dagger_episodes=2", "grad_steps=20", "value_episodes=2", "value_steps=60",
    "validation_episodes=2", "margins=[0.0]", "value_margins=[0.0, 1.0e9]",
]
