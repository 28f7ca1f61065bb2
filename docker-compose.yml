# tpq on PostgreSQL with job workers and two API replicas (docs/deploy.md):
#   TPQ_DB_PASSWORD=... TPQ_ADMIN_TOKEN="$(openssl rand -hex 24)" docker compose up --build
#   docker compose up --scale worker=4 --scale web=3    # workers: one per core, here or elsewhere
# `proxy` (nginx) spreads the requests over the `web` replicas, which run no learner
# (`tpq serve --no-workers`): every computation is a job in PostgreSQL that a `worker` takes,
# the experiment sweeps queued with `tpq experiment --db URL` too. The proxy's port is
# published on 127.0.0.1 only: put it behind a TLS proxy to serve it further.
name: tpq

x-tpq-database: &database
  TPQ_DATABASE_URL: postgresql+psycopg://tpq:${TPQ_DB_PASSWORD:?set TPQ_DB_PASSWORD}@db/tpq

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: tpq
      POSTGRES_DB: tpq
      POSTGRES_PASSWORD: ${TPQ_DB_PASSWORD:?set TPQ_DB_PASSWORD}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U tpq -d tpq"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  web:
    build: .
    command: ["tpq", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-workers"]
    environment:
      <<: *database
      TPQ_ADMIN_TOKEN: ${TPQ_ADMIN_TOKEN:?set TPQ_ADMIN_TOKEN}
      # uvicorn's own variable: take the client address from the proxy's X-Forwarded-For (the
      # per-address creation limits); only the proxy reaches this port
      FORWARDED_ALLOW_IPS: "*"
    expose:
      - "8000"
    depends_on:
      db:
        condition: service_healthy
    deploy:
      replicas: 2
    restart: unless-stopped

  proxy:
    image: nginx:1.27
    configs:
      - source: nginx
        target: /etc/nginx/conf.d/default.conf
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      - web
    restart: unless-stopped

  worker:
    build: .
    command: ["tpq", "worker", "--stalled-after", "30"]
    environment:
      <<: *database
    depends_on:
      db:
        condition: service_healthy
    deploy:
      replicas: 2
    # a stop lets the running job finish (a Bicycle run can take half an hour); after this the
    # job is abandoned and another worker redoes it
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata: {}

configs:
  nginx:
    # every replica of `web` is an upstream server (Docker's DNS gives all their addresses); a
    # request that cannot reach one is sent to the next: an answer sent twice is stored once
    content: |
      upstream tpq_api {
        server web:8000;
      }
      server {
        listen 8000;
        client_max_body_size 64k;
        location / {
          proxy_pass http://tpq_api;
          proxy_http_version 1.1;
          proxy_set_header Host $$host;
          proxy_set_header X-Forwarded-For $$proxy_add_x_forwarded_for;
          proxy_set_header X-Forwarded-Proto $$scheme;
          proxy_read_timeout 120s;
          proxy_next_upstream error timeout non_idempotent;
        }
      }
