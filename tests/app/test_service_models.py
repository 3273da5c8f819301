"""GET /models, POST /models/reload, probes, metrics, settings and the app factory."""

from __future__ import annotations

import json
import logging
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from app_support import API_KEY, SMALL_N, full_life
from pydantic import ValidationError

from app.core.config import DEFAULT_DATABASE_URL, Settings
from app.main import create_app

MODEL_IDS = [
    "idle",
    "small-crowded",
    "small-history",
    "small-idle",
    "small-replace",
    "small-replace-better",
    "small-replace-worse",
    "tiny-td3",
]


def _copy_model(source: Path, target_root: Path, model_id: str, created_at: str | None = None):
    folder = target_root / model_id
    shutil.copytree(source, folder)
    manifest_path = folder / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["model_id"] = model_id
    if created_at is not None:
        manifest["created_at"] = created_at
    manifest_path.write_text(json.dumps(manifest))
    return folder


@pytest.fixture
def own_models(models_dir: Path, tmp_path: Path) -> Path:
    """A models folder this test may break: copies of small-replace and small-idle."""
    root = tmp_path / "own-models"
    root.mkdir()
    _copy_model(models_dir / "small-replace", root, "alpha", "2026-01-01T00:00:00Z")
    _copy_model(models_dir / "small-idle", root, "beta", "2026-06-01T00:00:00Z")
    return root


def test_models_lists_manifests_and_the_active_one(client):
    body = client.get("/models").json()
    assert body["active_model"] == "tiny-td3"  # models/DEFAULT
    assert [m["id"] for m in body["models"]] == MODEL_IDS
    assert body["errors"] == {}
    tiny = next(m for m in body["models"] if m["id"] == "tiny-td3")
    assert tiny["active"] is True and tiny["algorithm"] == "TD3" and tiny["n_cutters"] == 41
    assert tiny["manifest"]["net_arch"] == [16]
    assert tiny["manifest"]["observation_shape"] == [41]
    assert sum(m["active"] for m in body["models"]) == 1


def test_active_model_setting_beats_the_default_file(make_client):
    client = make_client(active_model="small-replace")
    assert client.get("/models").json()["active_model"] == "small-replace"
    body = client.post("/recommend", json={"cutter_life": [1.0] * SMALL_N}).json()
    assert body["model"]["id"] == "small-replace"


def test_without_default_the_newest_is_active(make_client, own_models):
    client = make_client(models_dir=own_models)
    assert client.get("/models").json()["active_model"] == "beta"


def test_reload_reports_broken_checkpoints_and_keeps_the_active_one(make_client, own_models):
    (own_models / "DEFAULT").write_text("alpha")
    client = make_client(models_dir=own_models)
    assert client.get("/models").json()["active_model"] == "alpha"

    (own_models / "alpha" / "policy.pt").write_bytes(b"not a tensor file")
    (own_models / "broken").mkdir()
    (own_models / "broken" / "manifest.json").write_text("{not json")
    response = client.post("/models/reload")
    assert response.status_code == 200
    body = response.json()
    assert body["active_model"] == "alpha"
    assert set(body["errors"]) == {"alpha", "broken"}
    assert "sha256" in body["errors"]["alpha"]
    assert "still serving the version loaded before" in body["errors"]["alpha"]
    assert "not valid JSON" in body["errors"]["broken"]
    recommend = client.post("/recommend", json={"cutter_life": [1.0] * SMALL_N})
    assert recommend.status_code == 200
    assert recommend.json()["model"]["id"] == "alpha"
    assert client.get("/readyz").status_code == 200


def test_reload_picks_up_new_models_and_a_new_default(make_client, models_dir, own_models):
    client = make_client(models_dir=own_models)
    _copy_model(models_dir / "small-replace", own_models, "gamma")
    (own_models / "DEFAULT").write_text("gamma\n")
    body = client.post("/models/reload").json()
    assert body["active_model"] == "gamma"
    assert "gamma" in [m["id"] for m in body["models"]]

    (own_models / "DEFAULT").write_text("no-such-model")
    body = client.post("/models/reload").json()
    assert body["active_model"] == "gamma"
    assert "'no-such-model'" in body["errors"]["<active>"]
    assert "keeping 'gamma' active" in body["errors"]["<active>"]

    shutil.rmtree(own_models / "beta")
    body = client.post("/models/reload").json()
    assert "beta" not in [m["id"] for m in body["models"]]


class _Exploit:
    marker: Path

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def test_a_pickle_in_a_checkpoint_is_never_run(make_client, own_models, tmp_path):
    import hashlib

    marker = tmp_path / "marker"
    exploit = _Exploit()
    exploit.marker = marker
    weights = own_models / "beta" / "policy.pt"
    weights.write_bytes(pickle.dumps({"actor.mu.0.weight": exploit}))
    manifest_path = own_models / "beta" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
    manifest_path.write_text(json.dumps(manifest))
    client = make_client(models_dir=own_models)
    body = client.get("/models").json()
    assert "beta" in body["errors"]
    assert [m["id"] for m in body["models"]] == ["alpha"]
    assert not marker.exists()


def test_a_checkpoint_that_does_not_fit_its_site_is_refused(make_client, own_models):
    manifest_path = own_models / "beta" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["site_config"]["cutterhead_diameter"] = 8.0  # 41 cutters, weights for 5
    manifest_path.write_text(json.dumps(manifest))
    records: list[logging.LogRecord] = []
    handler = logging.Handler(level=logging.ERROR)
    handler.emit = records.append
    logger = logging.getLogger("app")
    logger.addHandler(handler)
    try:
        body = make_client(models_dir=own_models).get("/models").json()
    finally:
        logger.removeHandler(handler)
    assert "does not fit" in body["errors"]["beta"]
    refused = [r.getMessage() for r in records if "refused" in r.getMessage()]
    assert len(refused) == 1
    assert refused[0].startswith("checkpoint beta refused:") and "41 cutters" in refused[0]


def test_healthz_and_readyz(client, make_client, tmp_path):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json() == {
        "ready": True,
        "model_loaded": True,
        "active_model": "tiny-td3",
        "database": True,
        "detail": [],
    }
    empty = make_client(models_dir=tmp_path / "none", database_url=f"sqlite:///{tmp_path}/b.db")
    not_ready = empty.get("/readyz")
    assert not_ready.status_code == 503
    assert not_ready.json()["model_loaded"] is False
    assert not_ready.json()["detail"] == ["no active model is loaded"]
    assert empty.get("/healthz").status_code == 200


def test_readyz_reports_an_unreachable_database(client, monkeypatch):
    from sqlalchemy.exc import OperationalError

    def down():
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    monkeypatch.setattr(client.app.state.database, "ping", down)
    response = client.get("/readyz")
    assert response.status_code == 503
    assert response.json()["database"] is False
    assert "database not reachable" in response.json()["detail"][0]


def test_metrics_count_requests(client):
    client.post("/recommend", json={"cutter_life": full_life()})
    client.get("/healthz")
    text = client.get("/metrics").text
    assert 'http_requests_total{handler="/recommend",method="POST",status="2xx"} 1.0' in text
    assert "http_request_duration_seconds" in text


def test_openapi_and_docs(client, make_client):
    spec = client.get("/openapi.json").json()
    for path in ("/recommend", "/evaluate", "/feedback", "/feedback/export", "/models",
                 "/models/reload", "/healthz", "/readyz"):
        assert path in spec["paths"]
    # An open service declares no key; one with a key declares it where it is needed.
    assert "securitySchemes" not in spec["components"]
    keyed = make_client(api_key=API_KEY).get("/openapi.json").json()
    assert "X-API-Key" in json.dumps(keyed["components"]["securitySchemes"])
    assert "401" in keyed["paths"]["/recommend"]["post"]["responses"]
    assert "422" in spec["paths"]["/recommend"]["post"]["responses"]
    assert "404" in spec["paths"]["/recommend"]["post"]["responses"]
    assert client.get("/docs").status_code == 200


def test_cors_allows_the_configured_origin(make_client):
    client = make_client(cors_origins="https://ops.example, https://site.example")
    preflight = client.options(
        "/recommend",
        headers={"Origin": "https://site.example", "Access-Control-Request-Method": "POST"},
    )
    assert preflight.headers["access-control-allow-origin"] == "https://site.example"
    other = client.get("/healthz", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in other.headers


def test_settings_come_from_the_environment(monkeypatch, tmp_path, models_dir):
    monkeypatch.setenv("TBM_MODELS_DIR", str(models_dir))
    monkeypatch.setenv("TBM_DATABASE_URL", f"sqlite:///{tmp_path}/env.db")
    monkeypatch.setenv("TBM_ACTIVE_MODEL", "small-idle")
    monkeypatch.setenv("TBM_API_KEY", API_KEY)
    monkeypatch.setenv("TBM_CORS_ORIGINS", "https://a.example,https://b.example")
    monkeypatch.setenv("TBM_LOG_LEVEL", "warning")
    settings = create_app().state.settings
    assert settings.models_dir == models_dir
    assert settings.database_url == f"sqlite:///{tmp_path}/env.db"
    assert settings.active_model == "small-idle"
    assert settings.api_key.get_secret_value() == API_KEY
    assert settings.cors_origins == ["https://a.example", "https://b.example"]
    assert settings.log_level == "WARNING"
    monkeypatch.setenv("TBM_API_KEY", "")
    monkeypatch.setenv("TBM_ACTIVE_MODEL", "")
    settings = create_app().state.settings
    assert settings.api_key is None and settings.active_model is None


def test_settings_defaults_and_errors(monkeypatch):
    for name in ("MODELS_DIR", "DATABASE_URL", "ACTIVE_MODEL", "API_KEY", "CORS_ORIGINS"):
        monkeypatch.delenv(f"TBM_{name}", raising=False)
    settings = Settings()
    assert settings.models_dir == Path("models")
    assert settings.database_url == DEFAULT_DATABASE_URL
    assert DEFAULT_DATABASE_URL.startswith("sqlite:///data/")
    monkeypatch.setenv("TBM_LOG_LEVEL", "loud")
    with pytest.raises(ValidationError, match="log_level"):
        Settings()


def test_two_apps_in_one_process_keep_their_own_database(make_client, tmp_path):
    first = make_client()
    second = make_client(database_url=f"sqlite:///{tmp_path}/second.db", api_key=API_KEY)
    rec = first.post("/recommend", json={"cutter_life": full_life()}).json()["recommendation_id"]
    assert first.post("/feedback", json={"recommendation_id": rec, "decision": "accepted"})
    assert first.get("/feedback").json()["total"] == 1
    assert second.get("/feedback", headers={"X-API-Key": API_KEY}).json()["total"] == 0
    missing = second.post(
        "/feedback",
        json={"recommendation_id": rec, "decision": "accepted"},
        headers={"X-API-Key": API_KEY},
    )
    assert missing.status_code == 404
    assert torch.get_num_threads() == 1


def test_metrics_handler_names_are_cached_within_a_bound(client, monkeypatch):
    from app.api import metrics

    monkeypatch.setattr(metrics, "MAX_CACHED_PATHS", 2)
    for path in ("/healthz", "/healthz", "/static/css/app.css", "/nope-1", "/nope-2"):
        client.get(path)
    text = client.get("/metrics").text
    assert 'http_requests_total{handler="/healthz",method="GET",status="2xx"} 2.0' in text
    assert 'handler="/static",method="GET",status="2xx"' in text
    layer = client.app.middleware_stack
    while not isinstance(layer, metrics.CachedHandlerMetrics):
        layer = layer.app
    assert len(layer._handlers) == 2  # the paths past the bound were named, not kept
