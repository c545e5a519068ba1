# docker compose -f docker/compose.yaml up -d --build
# Dashboard and API on http://localhost:8000/ ; maps persist in the volume slamd-data.
name: slamd

services:
  slamd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: slamd:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
    ports:
      - "8000:8000"
    volumes:
      - slamd-data:/data
    restart: unless-stopped
    # SQLite commits every scan before replying; give in-flight requests time to finish.
    stop_grace_period: 30s
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3

volumes:
  slamd-data:
