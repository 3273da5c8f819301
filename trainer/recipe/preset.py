"""The settings of the site recipe (``trainer/presets/critic-plan.yaml``), validated by pydantic.

A recipe preset is told apart from a Stable-Baselines3 preset by its ``recipe`` field. Every field
is a plain YAML value with a one-line description, and ``--set KEY=VALUE`` overrides any of them
(``trainer.presets.apply_overrides``), so the command in a model's manifest remakes it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = ["RecipePreset"]


class RecipePreset(BaseModel):
    """Stages of ``python -m trainer train`` for a site: tune the rules, fit the candidate
    critic, distil into the TD3 actor, train the TD3 critic for that actor, evaluate."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    recipe: Literal["critic-plan"] = Field(description="Which recipe these settings are for.")
    description: str = Field("", description="One line on what the preset is for.")
    # Stage 1: the site's rules.
    rule_episodes: int = Field(30, ge=1, description="Training episodes per rule grid point.")
    # Stage 2: the candidate critic.
    critic_episodes: int = Field(
        60, ge=1, description="Rule-driven training episodes whose entries are labelled."
    )
    futures: int = Field(64, ge=1, description="Sampled futures that score each candidate plan.")
    rollout_horizon: int = Field(100, ge=1, description="Strokes of each sampled future.")
    terminal_price: float = Field(
        1.0, ge=0, description="Credit for life left after a rollout, in replacement penalties."
    )
    horizons: list[float] = Field(
        [25, 50, 100, 200], description="Candidates renewing cutters failing within h strokes."
    )
    span_horizons: list[float] = Field(
        [100, 300], description="Candidates renewing such cutters inside the entry's span only."
    )
    life_levels: list[float] = Field([0.5], description="Candidates renewing every cutter below.")
    scale_horizons: bool = Field(
        True, description="Scale the stroke horizons by the site's outer-cutter life (1: default)."
    )
    critic_hidden: int = Field(128, ge=1, le=4096, description="Candidate critic's hidden width.")
    critic_steps: int = Field(4000, ge=1, description="Candidate critic gradient steps.")
    margins: list[float] = Field(
        [0.0, 0.01, 0.02], min_length=1, description="Critic margins tried on validation."
    )
    # Stage 3: the TD3 actor.
    net_arch: list[int] = Field([256, 256], min_length=1, description="Actor hidden sizes.")
    demo_episodes: int = Field(50, ge=1, description="Episodes the critic's policy drives.")
    dagger_rounds: int = Field(4, ge=0, description="DAgger rounds after behaviour cloning.")
    dagger_episodes: int = Field(25, ge=1, description="Episodes the actor drives per round.")
    grad_steps: int = Field(2500, ge=1, description="Actor gradient steps per round (BC: 2x).")
    batch_size: int = Field(512, ge=1, description="Actor minibatch size.")
    learning_rate: float = Field(1e-3, gt=0, le=1, description="Actor Adam learning rate.")
    acting_weight: float = Field(2.0, gt=0, description="Loss weight of the acting entries.")
    acting_fraction: float = Field(
        0.2, ge=0, lt=1, description="Share of every minibatch drawn from acting states."
    )
    teacher: Literal["critic", "planner"] = Field(
        "critic",
        description="The actor's teacher at entry states: the critic's policy, or the rollout "
        "planner (tbmsim.planner, the ground read from the stroke before).",
    )
    planner_futures: int = Field(
        512, ge=2, description="Sampled futures per decision of the planner teacher."
    )
    planner_ground: bool = Field(
        True, description="The planner teacher reads the ground from the stroke before."
    )
    # Stage 4: the TD3 critic for the fixed actor.
    gamma: float = Field(0.9766519262714228, gt=0, lt=1, description="Discount (Table B1).")
    value_episodes: int = Field(
        40, ge=1, description="Training episodes whose strokes the TD3 critic learns from."
    )
    value_explore: float = Field(
        0.3, ge=0, le=1, description="Share of entry strokes played with the rule's or no plan."
    )
    value_steps: int = Field(6000, ge=0, description="TD3 critic gradient steps (0: no critic).")
    value_batch_size: int = Field(256, ge=1, description="TD3 critic minibatch size.")
    value_learning_rate: float = Field(3e-4, gt=0, le=1, description="TD3 critic learning rate.")
    value_tau: float = Field(0.01, gt=0, le=1, description="Polyak rate of the critic's target.")
    value_margins: list[float] = Field(
        [0.0, 0.05, 0.1, 0.25, 1.0e9],
        min_length=1,
        description="Value lead the rule's plan needs to be advised, tried on validation.",
    )
    # Throughout.
    validation_episodes: int = Field(20, ge=1, description="Validation episodes per check.")
    workers: int = Field(2, ge=1, le=64, description="Worker processes for labelling and rules.")

    @field_validator("horizons", "span_horizons", "life_levels")
    @classmethod
    def _positive(cls, values: list[float]) -> list[float]:
        if any(not v > 0 for v in values):
            raise ValueError("each value must be above 0")
        return values

    @field_validator("net_arch")
    @classmethod
    def _sizes(cls, sizes: list[int]) -> list[int]:
        if any(size < 1 for size in sizes):
            raise ValueError("layer sizes must be at least 1")
        return sizes

    @field_validator("margins", "value_margins")
    @classmethod
    def _margins(cls, values: list[float]) -> list[float]:
        if any(not v >= 0 for v in values):
            raise ValueError("margins must be at least 0")
        return values

    @model_validator(mode="after")
    def _some_candidates(self) -> RecipePreset:
        if not (self.horizons or self.span_horizons or self.life_levels):
            raise ValueError("horizons, span_horizons and life_levels: at least one candidate")
        return self
