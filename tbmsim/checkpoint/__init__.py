"""What a trained policy *is*, shared by the trainer and the service: a checkpoint folder
holding ``manifest.json`` (a :class:`Manifest`) and ``policy.pt``, the Stable-Baselines3
policy's ``state_dict()`` saved with ``torch.save``.

Loading never unpickles anything but tensors (``torch.load(weights_only=True)``), checks the
weights' SHA-256 against the manifest and their shapes against the site, and rebuilds the
networks as plain torch modules, so inference needs no Stable-Baselines3 object. Nothing in this
package imports Stable-Baselines3: saving an SB3 agent as a checkpoint and rebuilding one from it
live in ``trainer.agents``.

- :mod:`~tbmsim.checkpoint.manifest`: the manifest's schema (version 2; version 1 is upgraded
  as it is read);
- :mod:`~tbmsim.checkpoint.summary`: its typed validation and held-out evaluation;
- :mod:`~tbmsim.checkpoint.features`: the observation features and the one :class:`Observer`
  that builds them (for requests, for the training env and for research);
- :mod:`~tbmsim.checkpoint.networks`: the SB3 weight layouts as plain torch forward passes;
- :mod:`~tbmsim.checkpoint.files`: bounded, hashed, atomic reads and writes;
- :mod:`~tbmsim.checkpoint.loading`: :class:`Checkpoint`, :func:`load_checkpoint`,
  :func:`scan_models`.

The target networks (``actor_target``, ``critic_target``) are not saved: they are not needed for
inference, and they would double the file.
"""

from tbmsim.checkpoint.errors import CheckpointError
from tbmsim.checkpoint.features import (
    DEFAULT_FEATURES,
    HISTORY_FREE_FEATURES,
    OBSERVATION_FEATURES,
    STROKES_LEFT_SCALE,
    FeatureCritic,
    FeatureObservation,
    FeatureRule,
    Observer,
    RuleSpec,
    build_observation,
    critic_rule,
    make_feature_rule,
    site_mean_wear,
)
from tbmsim.checkpoint.files import (
    load_tensors,
    read_manifest,
    read_planner_evaluation,
    save_tensors,
    sha256_of,
    write_manifest,
    write_planner_evaluation,
)
from tbmsim.checkpoint.loading import Checkpoint, load_checkpoint, scan_models
from tbmsim.checkpoint.manifest import MANIFEST_FILE, MODEL_ID_PATTERN, SCHEMA_VERSION, Manifest
from tbmsim.checkpoint.networks import TARGET_PREFIXES
from tbmsim.checkpoint.summary import (
    PLANNER_EVALUATION_FILE,
    AgentValidation,
    CalibrationFigures,
    HeldOutEvaluation,
    PairedDifference,
    ParentComparison,
    PlannerEvaluation,
    PolicyRow,
    RetrainSummary,
    SiteRules,
    TunedRule,
    ValidationSummary,
    ValueCalibration,
)

__all__ = [
    "AgentValidation",
    "CalibrationFigures",
    "Checkpoint",
    "CheckpointError",
    "DEFAULT_FEATURES",
    "FeatureCritic",
    "FeatureObservation",
    "FeatureRule",
    "HISTORY_FREE_FEATURES",
    "HeldOutEvaluation",
    "MANIFEST_FILE",
    "PLANNER_EVALUATION_FILE",
    "MODEL_ID_PATTERN",
    "Manifest",
    "OBSERVATION_FEATURES",
    "Observer",
    "PlannerEvaluation",
    "PairedDifference",
    "ParentComparison",
    "PolicyRow",
    "RetrainSummary",
    "RuleSpec",
    "SCHEMA_VERSION",
    "SiteRules",
    "TunedRule",
    "STROKES_LEFT_SCALE",
    "TARGET_PREFIXES",
    "ValidationSummary",
    "ValueCalibration",
    "build_observation",
    "critic_rule",
    "load_checkpoint",
    "load_tensors",
    "make_feature_rule",
    "read_manifest",
    "read_planner_evaluation",
    "save_tensors",
    "scan_models",
    "sha256_of",
    "site_mean_wear",
    "write_manifest",
    "write_planner_evaluation",
]
