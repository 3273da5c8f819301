"""Settings of the service, read from the environment (prefix ``TBM_``).

``create_app()`` reads a fresh ``Settings()`` each call (tests pass their own), and routes get the
settings of their app (``app.api.deps.SettingsDep``). ``get_settings()`` is the cached,
process-wide read for code outside an app: the Alembic command line.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEFAULT_DATABASE_URL = "sqlite:///data/recommender.sqlite"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TBM_", extra="ignore")

    models_dir: Path = Field(Path("models"), description="Folder of <model_id>/ checkpoints.")
    database_url: str = Field(
        DEFAULT_DATABASE_URL,
        description="SQLAlchemy URL: sqlite:///path or postgresql+psycopg://user:pw@host/db.",
    )
    active_model: str | None = Field(
        None, description="Model id to serve by default (else models/DEFAULT, else the newest)."
    )
    api_key: SecretStr | None = Field(
        None,
        description="When set, every write (POST /recommend included) and every read of "
        "operators' names and comments needs a key in the X-API-Key header; this one grants "
        "all. Unset: the service is open (a local `make run`), and says so at start-up.",
    )
    recommend_key: SecretStr | None = Field(
        None, description="A key of the TBM's own software: POST /recommend only."
    )
    operator_key: SecretStr | None = Field(
        None,
        description="An operator's key: POST /recommend, POST /feedback and the reads of "
        "feedback and history.",
    )
    reader_key: SecretStr | None = Field(
        None, description="A reader's key: the reads of feedback and history only."
    )
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Comma-separated origins allowed by CORS."
    )
    max_body_bytes: int = Field(
        1 << 20, ge=1024, le=1 << 30, description="Larger request bodies are refused with 413."
    )
    sqlite_synchronous: Literal["FULL", "NORMAL"] = Field(
        "FULL",
        description="SQLite's synchronous pragma (WAL mode). FULL: a committed row survives a "
        "power cut. NORMAL: no fsync per commit; a committed row survives a crash of the "
        "process but not a power cut or an OS crash. Ignored on PostgreSQL.",
    )
    torch_threads: int = Field(1, ge=1, le=64, description="torch threads for inference.")
    rule_settings: Path | None = Field(
        None,
        description="Rule settings YAML the baseline rule comes from (a site's own "
        "`python -m tbmsim tune-rules --site ... --out FILE`); unset: the repo's, tuned for the "
        "default site.",
    )
    fleet: Path | None = Field(
        None,
        description="Fleet YAML: TBM id -> model id (one line each, `TBM-7: site-9.4m-250k`). A "
        "request with that tbm_id and no `model` is answered by that model.",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "INFO"

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("log_level", "sqlite_synchronous", mode="before")
    @classmethod
    def _upper_level(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @field_validator(
        "active_model",
        "api_key",
        "recommend_key",
        "operator_key",
        "reader_key",
        "rule_settings",
        "fleet",
        mode="before",
    )
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        # docker compose passes `TBM_API_KEY=` for an unset variable; that must not mean "".
        return None if value == "" else value

    @model_validator(mode="after")
    def _roles_need_the_api_key(self) -> Settings:
        # A role key alone would leave every other route without any key that opens it, and
        # "open unless TBM_API_KEY is set" stays the one rule to remember.
        if self.api_key is None:
            for name in ("recommend_key", "operator_key", "reader_key"):
                if getattr(self, name) is not None:
                    raise ValueError(f"TBM_{name.upper()} needs TBM_API_KEY to be set too")
        return self


@lru_cache
def get_settings() -> Settings:
    return Settings()
