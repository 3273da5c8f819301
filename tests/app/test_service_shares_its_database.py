"""One database per site: the service's tables and Optuna's studies side by side, whichever
starts first, and ``trainer retrain`` reading the service's feedback from it. On SQLite and
PostgreSQL (a fresh schema per test). The trainer's workers on such a database are tested in
tests/trainer/test_shared_study.py."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from app_support import SMALL_N
from database_support import BACKENDS, fresh_database_url
from sqlalchemy import inspect, text

from app.db.session import LEGACY_VERSION_TABLE, VERSION_TABLE, make_engine
from tbmsim.checkpoint import load_checkpoint
from trainer.retrain import load_feedback_transitions
from trainer.storage import open_storage

SERVICE_TABLES = {"recommendations", "feedback", VERSION_TABLE}


@pytest.fixture(params=BACKENDS)
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    with fresh_database_url(request.param, tmp_path) as url:
        yield url


def _run_trials(url: str, study_name: str, trials: int) -> None:
    """Trials through the storage set-up ``trainer optimize`` uses (no training: the
    database is what is tested)."""
    storage = open_storage(url)
    try:
        study = optuna.create_study(study_name=study_name, storage=storage, load_if_exists=True)
        study.optimize(lambda trial: trial.suggest_float("x", 0.0, 1.0), n_trials=trials)
    finally:
        storage.engine.dispose()


def _recommend_and_accept(client) -> str:
    response = client.post(
        "/recommend",
        json={"cutter_life": [0.5] * (SMALL_N - 1) + [0.0], "model": "small-replace",
              "tbm_id": "S"},
    )
    assert response.status_code == 200, response.text
    recommendation = response.json()
    assert recommendation["replace"] == [SMALL_N - 1]
    feedback = client.post(
        "/feedback",
        json={"recommendation_id": recommendation["recommendation_id"], "decision": "accepted"},
    )
    assert feedback.status_code == 201, feedback.text
    return recommendation["recommendation_id"]


@pytest.mark.parametrize("first", ["service", "optuna"])
def test_the_service_and_optuna_share_one_database_whichever_starts_first(
    make_client, models_dir, fresh_url, first
):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if first == "optuna":
        _run_trials(fresh_url, "site-study", 2)
    client = make_client(database_url=fresh_url)
    recommendation_id = _recommend_and_accept(client)
    if first == "service":
        _run_trials(fresh_url, "site-study", 2)
    client.__exit__(None, None, None)

    # Both start again on the database the other has written to.
    restarted = make_client(database_url=fresh_url)
    assert restarted.get("/readyz").status_code == 200
    assert restarted.get("/feedback").json()["items"][0]["recommendation_id"] == recommendation_id
    _run_trials(fresh_url, "site-study", 1)

    engine = make_engine(fresh_url)
    try:
        tables = set(inspect(engine).get_table_names())
        with engine.connect() as conn:
            ours = conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalars().all()
            optunas = conn.execute(
                text(f"SELECT version_num FROM {LEGACY_VERSION_TABLE}")
            ).scalars().all()
    finally:
        engine.dispose()
    assert SERVICE_TABLES <= tables and {"studies", "trials", "version_info"} <= tables
    assert ours == ["0003"]
    assert len(optunas) == 1 and optunas[0] != "0003"
    assert len(optuna.load_study(study_name="site-study", storage=fresh_url).trials) == 3

    # trainer retrain reads the operator's feedback from the same database.
    transitions, skipped = load_feedback_transitions(
        load_checkpoint(models_dir / "small-replace"), fresh_url
    )
    assert [t.recommendation_id for t in transitions] == [recommendation_id]
    assert not skipped
