# tpq on PostgreSQL with job workers (docs/deploy.md):
#   TPQ_DB_PASSWORD=... TPQ_ADMIN_TOKEN="$(openssl rand -hex 24)" docker compose up --build
#   docker compose up --scale worker=4        # one worker per core, on this or other machines
# The web app is one process per database for now (issue 15: stateless replicas are to come);
# the workers run the experiment sweeps queued with `tpq experiment --db URL`. The app's port is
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
    command: ["tpq", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *database
      TPQ_ADMIN_TOKEN: ${TPQ_ADMIN_TOKEN:?set TPQ_ADMIN_TOKEN}
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      db:
        condition: service_healthy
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
