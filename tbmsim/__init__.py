"""tbmsim: the TunnRL-CC cutter-changing simulation shared by the trainer and the service."""

from gymnasium.envs.registration import register, registry

from tbmsim.actions import Move, Plan, PlanError, PlanOutcome, apply_plan, decode, encode
from tbmsim.config import ConfigError, SiteConfig, load_config, save_config
from tbmsim.env import ENV_ID, CutterChangingEnv
from tbmsim.reward import reward

__all__ = [
    "ENV_ID",
    "ConfigError",
    "CutterChangingEnv",
    "Move",
    "Plan",
    "PlanError",
    "PlanOutcome",
    "SiteConfig",
    "apply_plan",
    "decode",
    "encode",
    "load_config",
    "reward",
    "save_config",
]

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="tbmsim.env:CutterChangingEnv")
