"""The checkpoints the service can answer with, which one is active, and which TBM each
answers (the fleet file, ``TBM_FLEET``).

A scan of ``models_dir`` (``tbmsim.checkpoint.scan_models``) yields a new immutable
:class:`ModelSet` that replaces the old one in a single assignment, so a request always sees a
consistent set. A reload never makes things worse: a folder that fails to load keeps the
version loaded before it (reported in ``errors``), and the active model stays when the one the
settings now name cannot be loaded.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from app.core.logging import note_model
from tbmsim.checkpoint import Checkpoint, scan_models

log = logging.getLogger(__name__)

DEFAULT_FILE = "DEFAULT"


@dataclass(frozen=True)
class ModelSet:
    models: dict[str, Checkpoint] = field(default_factory=dict)
    active_id: str | None = None
    errors: dict[str, str] = field(default_factory=dict)
    fleet: dict[str, str] = field(default_factory=dict)

    @property
    def active(self) -> Checkpoint | None:
        return self.models.get(self.active_id) if self.active_id else None

    def cutter_counts(self) -> dict[int, list[str]]:
        """Cutter count -> the ids of the loaded models for a head of that many cutters."""
        counts: dict[int, list[str]] = {}
        for model_id in sorted(self.models):
            counts.setdefault(self.models[model_id].n_cutters, []).append(model_id)
        return dict(sorted(counts.items()))


class FleetError(ValueError):
    """A fleet file that cannot be read, or that maps a TBM to a model that is not loaded."""


def load_fleet(path: Path, models: dict[str, Checkpoint]) -> dict[str, str]:
    """The fleet YAML (TBM id -> model id), every model checked against those loaded."""
    try:
        fleet = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise FleetError(f"TBM_FLEET {path}: cannot read it: {err}") from None
    if fleet is None:
        return {}
    if not isinstance(fleet, dict):
        raise FleetError(f"TBM_FLEET {path}: must be a mapping of TBM id to model id")
    mapping = {}
    for tbm_id, model_id in fleet.items():
        if not isinstance(tbm_id, str | int) or not isinstance(model_id, str) or not model_id:
            raise FleetError(
                f"TBM_FLEET {path}: {tbm_id!r}: must map a TBM id to a model id, got {model_id!r}"
            )
        if model_id not in models:
            raise FleetError(
                f"TBM_FLEET {path}: {tbm_id}: model {model_id!r} is not loaded (loaded: "
                f"{', '.join(sorted(models)) or 'none'})"
            )
        mapping[str(tbm_id)] = model_id
    return mapping


class UnknownModelError(LookupError):
    def __init__(self, model_id: str) -> None:
        super().__init__(f"model {model_id!r} is not loaded")
        self.model_id = model_id


class NoActiveModelError(LookupError):
    pass


class ModelRegistry:
    def __init__(
        self, models_dir: Path, active_override: str | None = None, fleet: Path | None = None
    ) -> None:
        self.models_dir = Path(models_dir)
        self.active_override = active_override
        self.fleet_file = fleet
        self.current = ModelSet()
        self._lock = threading.Lock()

    def wanted_active(self, models: dict[str, Checkpoint]) -> tuple[str | None, str]:
        """The id the settings ask for, and where that choice came from."""
        if self.active_override:
            return self.active_override, "TBM_ACTIVE_MODEL"
        default_file = self.models_dir / DEFAULT_FILE
        try:
            named = default_file.read_text(encoding="utf-8").strip()
        except FileNotFoundError:
            named = ""
        except (OSError, UnicodeDecodeError) as err:
            log.error("cannot read %s: %s", default_file, err)
            named = ""
        if named:
            return named, str(default_file)
        if not models:
            return None, "no models"
        newest = max(models.values(), key=lambda c: (c.manifest.created_at, c.model_id))
        return newest.model_id, "newest by created_at"

    def reload(self, strict: bool = False) -> ModelSet:
        """Scan the models folder again. A fleet file that does not fit the models raises
        :class:`FleetError` when ``strict`` (the service's start), else keeps the fleet loaded
        before and reports it in ``errors``."""
        with self._lock:
            previous = self.current
            loaded, errors = scan_models(self.models_dir)
            for folder, message in errors.items():
                log.error("checkpoint %s refused: %s", folder, message)
            models = dict(loaded)
            errors = dict(errors)
            # A folder that broke since the last scan keeps serving its earlier version.
            for model_id, checkpoint in previous.models.items():
                folder = checkpoint.path.name
                if model_id not in models and folder in errors:
                    models[model_id] = checkpoint
                    errors[folder] += "; still serving the version loaded before"
            wanted, source = self.wanted_active(models)
            active = wanted
            if wanted is not None and wanted not in models:
                message = f"active model {wanted!r} (from {source}) is not loaded"
                if previous.active_id in models:
                    active = previous.active_id
                    message += f"; keeping {active!r} active"
                else:
                    active = None
                log.error(message)
                errors["<active>"] = message
            fleet = previous.fleet
            if self.fleet_file is not None:
                try:
                    fleet = load_fleet(self.fleet_file, models)
                except FleetError as err:
                    if strict:
                        raise
                    log.error("%s; keeping the fleet loaded before", err)
                    errors["<fleet>"] = f"{err}; keeping the fleet loaded before"
                    fleet = {t: m for t, m in previous.fleet.items() if m in models}
            self.current = ModelSet(models, active, errors, fleet)
            log.info(
                "models loaded: %s; active: %s (%s); fleet: %s",
                ", ".join(sorted(models)) or "none",
                active,
                source,
                ", ".join(f"{t} -> {m}" for t, m in sorted(fleet.items())) or "none",
            )
            return self.current

    def get(self, model_id: str | None, tbm_id: str | None = None) -> Checkpoint:
        """The named model; else the one the fleet maps ``tbm_id`` to; else the active one."""
        current = self.current
        if model_id is None and tbm_id is not None:
            model_id = current.fleet.get(tbm_id)
        if model_id is None:
            if current.active is None:
                raise NoActiveModelError("no active model is loaded")
            checkpoint = current.active
        else:
            try:
                checkpoint = current.models[model_id]
            except KeyError:
                raise UnknownModelError(model_id) from None
        # The request's log line names the model that answered it.
        note_model(checkpoint.model_id)
        return checkpoint
