# ATIG-DIRL: the web server (the default command) and, with `atig worker` as the command, a
# worker that runs job steps. Build: docker compose build (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
# torch first and pinned; pass --build-arg PIP_INDEX_URL=... to take a CPU-only wheel index
ARG PIP_INDEX_URL
RUN pip install --no-cache-dir torch==2.13.0
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY migrations ./migrations
COPY web ./web
# PostgreSQL (psycopg, with its own libpq) and the job queue (procrastinate) are core dependencies
RUN pip install --no-cache-dir -e .
ENV ATIG_DATA_DIR=/data
EXPOSE 8000
CMD ["atig", "serve", "--host", "0.0.0.0", "--port", "8000"]
