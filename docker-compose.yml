# meshgen under docker compose: Redis (append-only), the API, and workers that scale:
#
#   docker compose run --rm api meshgen keys create --tenant acme   # the API needs a key
#   docker compose up -d --scale worker=3
#
# The API and the workers share the data volume (results and API keys); Redis keeps its
# append-only file in its own volume. Workers exit when Redis goes away and are restarted.
services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: meshgen
    command: ["meshgen", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment:
      MESHGEN_REDIS_URL: redis://redis:6379/0
      MESHGEN_DATA_DIR: /data
    volumes:
      - meshgen-data:/data
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; u.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: meshgen
    command: ["meshgen", "worker", "--workers", "1"]
    environment:
      MESHGEN_REDIS_URL: redis://redis:6379/0
      MESHGEN_DATA_DIR: /data
      MESHGEN_MEMORY_LIMIT_MB: "3072"
    volumes:
      - meshgen-data:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    mem_limit: 4g
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  redis-data:
  meshgen-data:
