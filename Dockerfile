# tpq: the web app and REST API in a small image.
#   docker build -t tpq .
#   docker run -p 8000:8000 -v tpq-data:/data -e TPQ_ADMIN_TOKEN="$(openssl rand -hex 24)" tpq
# The SQLite database (and the replay cache) live in the volume /data; the container runs as the
# unprivileged user "tpq" (uid 10001). The server listens on all interfaces of the container only: publish
# the port to 127.0.0.1 (-p 127.0.0.1:8000:8000) or put it behind a TLS proxy.
FROM python:3.11-slim

# NUMBA_CACHE_DIR: numba keeps the compiled kernels of core/ where the unprivileged user may write
# (beside the sources in /app it may not, and then numba refuses to cache)
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    TPQ_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /app

COPY pyproject.toml README.md ./
COPY app ./app
COPY core ./core
COPY db ./db
COPY tpq_policy.py ./
COPY static ./static

# editable: the app finds static/ and db/migrations/ beside its sources in /app; [postgres]: the
# PostgreSQL driver and the job queue of `tpq worker` (docker-compose.yml)
RUN pip install --no-cache-dir -e '.[postgres]' \
    && groupadd --system --gid 10001 tpq \
    && useradd --system --uid 10001 --gid tpq --home-dir /app --shell /usr/sbin/nologin tpq \
    && mkdir -p /data \
    && chown tpq:tpq /data

# numeric, so that the host can map it (user "tpq")
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health', timeout=4)"]

CMD ["tpq", "serve", "--host", "0.0.0.0"]
