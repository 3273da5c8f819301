# docker compose up                       the service on SQLite (volume recommender-data)
# docker compose --profile postgres up    also PostgreSQL and a second service instance on it
#                                         (port 8001)
# docker compose --profile trainer run --rm trainer train --preset cpu-td3 --out /srv/models
# docker compose --profile trainer run --rm trainer retrain MODEL_ID \
#     --feedback sqlite:////srv/data/recommender.sqlite --out /srv/models
#                                         new checkpoints land in ./models; POST /models/reload
# Hyperparameter search, workers sharing one Optuna study in the compose PostgreSQL (the
# service's database too); each worker its own --seed, the best preset lands in
# ./trainer/presets (docs/trainer.md, "One study across machines"):
# docker compose --profile trainer up -d postgres
# docker compose --profile trainer run -d optimizer --study site-td3 --trials 20 --seed 1 \
#     --output /srv/presets/site-td3.yaml
# docker compose --profile trainer run -d optimizer --study site-td3 --trials 20 --seed 2 \
#     --output /srv/presets/site-td3.yaml
# docker compose --profile trainer run --rm optimizer --study site-td3 --report
# Set TBM_API_KEY in the environment (or .env) to protect every write and the reads of names and
# comments (docs/service.md, "Who may do what"); without it the service is open.

x-recommender: &recommender
  build: .
  image: tbm-cutter-advisor:latest
  command: ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "1"]
  volumes:
    - ./models:/srv/models:ro
  healthcheck:
    test:
      - CMD
      - python
      - -c
      - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
    interval: 30s
    timeout: 5s
    start_period: 30s
    retries: 3
  restart: unless-stopped

services:
  recommender:
    <<: *recommender
    ports:
      - "8000:8000"
    environment:
      TBM_MODELS_DIR: /srv/models
      TBM_DATABASE_URL: sqlite:////srv/data/recommender.sqlite
      TBM_ACTIVE_MODEL: ${TBM_ACTIVE_MODEL:-}
      TBM_API_KEY: ${TBM_API_KEY:-}
      TBM_CORS_ORIGINS: ${TBM_CORS_ORIGINS:-}
      TBM_LOG_LEVEL: ${TBM_LOG_LEVEL:-INFO}
      # A site's own tuned rule settings: a path inside the container (mount the file).
      TBM_RULE_SETTINGS: ${TBM_RULE_SETTINGS:-}
      # A path inside the container, e.g. /srv/models/fleet.yaml (TBM id -> model id).
      TBM_FLEET: ${TBM_FLEET:-}
    volumes:
      - ./models:/srv/models:ro
      - recommender-data:/srv/data

  postgres:
    # One database per site: the service's tables and the trainer's Optuna studies.
    profiles: ["postgres", "trainer"]
    image: postgres:15
    environment:
      POSTGRES_USER: tbm
      POSTGRES_PASSWORD: ${TBM_POSTGRES_PASSWORD:-tbm}
      POSTGRES_DB: tbm
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "tbm", "-d", "tbm"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  recommender-postgres:
    <<: *recommender
    profiles: ["postgres"]
    ports:
      - "8001:8000"
    environment:
      TBM_MODELS_DIR: /srv/models
      TBM_DATABASE_URL: postgresql+psycopg://tbm:${TBM_POSTGRES_PASSWORD:-tbm}@postgres:5432/tbm
      TBM_ACTIVE_MODEL: ${TBM_ACTIVE_MODEL:-}
      TBM_API_KEY: ${TBM_API_KEY:-}
      TBM_CORS_ORIGINS: ${TBM_CORS_ORIGINS:-}
      TBM_LOG_LEVEL: ${TBM_LOG_LEVEL:-INFO}
      # A site's own tuned rule settings: a path inside the container (mount the file).
      TBM_RULE_SETTINGS: ${TBM_RULE_SETTINGS:-}
      # A path inside the container, e.g. /srv/models/fleet.yaml (TBM id -> model id).
      TBM_FLEET: ${TBM_FLEET:-}
    depends_on:
      postgres:
        condition: service_healthy

  trainer:
    profiles: ["trainer"]
    build: .
    image: tbm-cutter-advisor:latest
    entrypoint: ["python", "-m", "trainer"]
    command: ["train", "--preset", "cpu-td3", "--out", "/srv/models"]
    # It writes new checkpoints into the host's ./models.
    user: "0:0"
    environment:
      # --feedback or --storage URL: postgresql+psycopg://tbm@postgres:5432/tbm
      PGPASSWORD: ${TBM_POSTGRES_PASSWORD:-tbm}
    volumes:
      - ./models:/srv/models
      - recommender-data:/srv/data
    restart: "no"

  # An Optuna worker on the compose PostgreSQL; run several (each its own --seed) for one study.
  optimizer:
    profiles: ["trainer"]
    build: .
    image: tbm-cutter-advisor:latest
    entrypoint:
      - python
      - -m
      - trainer
      - optimize
      - --storage
      # The password comes from PGPASSWORD, not the URL: the URL is printed and recorded.
      - postgresql+psycopg://tbm@postgres:5432/tbm
    command: ["--preset", "cpu-td3", "--study", "site-td3", "--trials", "20",
              "--output", "/srv/presets/site-td3.yaml"]
    # It writes the best preset into the host's ./trainer/presets.
    user: "0:0"
    environment:
      PGPASSWORD: ${TBM_POSTGRES_PASSWORD:-tbm}
    volumes:
      - ./trainer/presets:/srv/presets
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

volumes:
  recommender-data:
  postgres-data:
