# The reach-avoid verification service: docker build -t reachavoid . && docker run -p 8000:8000 reachavoid
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    REACHAVOID_DATA_DIR=/data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
COPY worker ./worker
RUN pip install . \
    && useradd --create-home --uid 10001 reachavoid \
    && mkdir -p /data \
    && chown reachavoid:reachavoid /data

USER reachavoid
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=30s --retries=3 \
    CMD python -c "import os, sys, urllib.request; port = os.environ.get('REACHAVOID_PORT', '8000'); \
sys.exit(urllib.request.urlopen(f'http://127.0.0.1:{port}/healthz', timeout=2).status != 200)"
# exec form of `python -m service --host 0.0.0.0`, so that `docker stop` (SIGTERM) reaches it: graceful shutdown
CMD ["python", "-m", "service", "--host", "0.0.0.0"]
