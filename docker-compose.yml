# A team installation: PostgreSQL, the ATIG-DIRL web server (it serves and enqueues job steps,
# ATIG_EXECUTOR=procrastinate) behind nginx on port 8000, and two workers that run the job
# steps (`atig worker`).
# Set ATIG_ADMIN_TOKEN (and POSTGRES_PASSWORD) in the environment or an .env file, then
#   docker compose up -d --build                  # more workers: --scale worker=4
name: atig

x-atig-image: &atig-image
  build:
    context: .
    args:  # torch's CPU build by default; TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 for CUDA
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
  image: atig-dirl:local

x-atig-database: &atig-database
  ATIG_DATABASE_URL: postgresql+psycopg://atig:${POSTGRES_PASSWORD:-atig}@db:5432/atig

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: atig
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-atig}
      POSTGRES_DB: atig
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U atig -d atig"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  server:
    <<: *atig-image
    command: ["atig", "serve", "--host", "0.0.0.0", "--port", "8000"]
    depends_on:
      db:
        condition: service_healthy
    environment:
      <<: *atig-database
      ATIG_EXECUTOR: procrastinate
      ATIG_ADMIN_TOKEN: ${ATIG_ADMIN_TOKEN:?set ATIG_ADMIN_TOKEN}
    expose:
      - "8000"
    volumes:
      - atig-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 30s
    restart: unless-stopped

  # the only published port: nginx in front of the server (deploy/nginx.conf), bounding idle
  # and slow connections at the edge, per client address
  proxy:
    image: nginx:1.27
    ports:
      - "8000:8000"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      server:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  worker:
    <<: *atig-image
    command: ["atig", "worker"]
    deploy:
      replicas: 2
    depends_on:
      db:
        condition: service_healthy
    environment:
      <<: *atig-database
    # A worker serves no port: the container lives as long as `atig worker` (its PID 1) does,
    # and this checks that the database it takes job steps from answers from here.
    healthcheck:
      test: ["CMD", "python", "-c", "import os, sqlalchemy as sa; e = sa.create_engine(os.environ['ATIG_DATABASE_URL'], connect_args={'connect_timeout': 3}); c = e.connect(); c.execute(sa.text('SELECT 1')); c.close()"]
      interval: 15s
      timeout: 10s
      retries: 5
      start_period: 30s
    # SIGTERM first: a worker stops taking steps and finishes the one it runs
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata:
  atig-data:
