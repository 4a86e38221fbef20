# meshgen: one image for the API and the workers (docker-compose.yml picks the command).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OPENBLAS_NUM_THREADS=1 \
    MESHGEN_DATA_DIR=/data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY meshing meshing
COPY worker worker
COPY service service
RUN pip install . \
    && useradd --create-home --uid 1000 meshgen \
    && mkdir -p /data && chown meshgen /data

USER meshgen
VOLUME /data
EXPOSE 8000
CMD ["meshgen", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
