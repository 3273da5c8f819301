# The recommender service (and, with another command, the trainer) on CPU.
#   docker build -t tbm-cutter-advisor .
#   docker run -p 8000:8000 -v tbm-data:/srv/data tbm-cutter-advisor
# The same pins as pyproject.toml; torch comes from PyTorch's CPU index, since the PyPI wheel
# pulls the multi-GB CUDA build.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1

WORKDIR /srv

RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# Dependencies first, so that a code change does not reinstall them.
COPY pyproject.toml README.md ./
COPY tbmsim tbmsim
COPY trainer trainer
COPY app app
RUN pip install .

COPY models models

# numba caches the compiled kernels here; filled once at build so a start loads them.
ENV NUMBA_CACHE_DIR=/srv/numba-cache
RUN useradd --system --uid 10001 --home-dir /srv tbm \
    && mkdir -p /srv/data /srv/numba-cache \
    && python -c "from app.services.kernels import warm_up; warm_up()" \
    && chown -R tbm /srv/data /srv/numba-cache
USER tbm

ENV TBM_MODELS_DIR=/srv/models \
    TBM_DATABASE_URL=sqlite:////srv/data/recommender.sqlite

EXPOSE 8000
VOLUME ["/srv/data"]
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
# One worker: SQLite has one writer, and the service keeps its models in process memory.
CMD ["uvicorn", "app.main:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "1"]
