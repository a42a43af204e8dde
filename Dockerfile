# ATIG-DIRL: the web server (the default command) and, with `atig worker` as the command, a
# worker that runs job steps. Build: docker compose build (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /app
# torch first and pinned, from PyTorch's CPU-only wheel index by default: the default index
# (PyPI) pulls the CUDA build, gigabytes this image never uses. For a CUDA image:
#   docker build --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
RUN pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY migrations ./migrations
COPY web ./web
# PostgreSQL (psycopg, with its own libpq) and the job queue (procrastinate) are core
# dependencies; torch is installed already, so pip keeps the one above
RUN pip install --no-cache-dir -e .
ENV ATIG_DATA_DIR=/data
EXPOSE 8000
CMD ["atig", "serve", "--host", "0.0.0.0", "--port", "8000"]
