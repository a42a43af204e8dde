# A team installation: the ATIG-DIRL server with PostgreSQL.
# Set ATIG_ADMIN_TOKEN (and POSTGRES_PASSWORD) in the environment or an .env file.
name: atig

services:
  db:
    image: postgres:16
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
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      ATIG_DATABASE_URL: postgresql+psycopg://atig:${POSTGRES_PASSWORD:-atig}@db:5432/atig
      ATIG_ADMIN_TOKEN: ${ATIG_ADMIN_TOKEN:?set ATIG_ADMIN_TOKEN}
    ports:
      - "8000:8000"
    volumes:
      - atig-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 30s
    restart: unless-stopped

volumes:
  pgdata:
  atig-data:
