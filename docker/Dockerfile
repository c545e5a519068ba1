# slamd: the HTTP service (`slamd serve`) with the embedded SQLite store in /data.
# Build from the repository root:  docker build -f docker/Dockerfile -t slamd .
# or use docker/compose.yaml:      docker compose -f docker/compose.yaml up -d
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Shared libraries the wheels link against but do not bundle (readelf -d on
# open3d/libOpen3D.so): libusb-1.0, libudev, libidn2, and libGL/libEGL/libX11, which
# open3d loads at import even when nothing is rendered. gtsam, kiss-icp, numpy and scipy
# bundle theirs.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libudev1 libidn2-0 libgl1 libegl1 libx11-6 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --system --uid 10001 --user-group --home-dir /home/slamd --create-home slamd \
    && mkdir -p /data && chown slamd:slamd /data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY slam ./slam
COPY server ./server
COPY docker/warm_numba.py /tmp/warm_numba.py
# numba caches compiled kernels next to the sources, which the service user cannot write
# (site-packages is root's), and fails at import if no cache dir is writable: give it one
# in the user's home, warmed here so the first requests do not wait ~40 s for compilation
ENV NUMBA_CACHE_DIR=/home/slamd/.cache/numba
RUN pip install . && python -c "import slam, server, open3d, gtsam" \
    && python /tmp/warm_numba.py && rm /tmp/warm_numba.py \
    && chown -R slamd:slamd /home/slamd/.cache

USER slamd
VOLUME ["/data"]
EXPOSE 8000

# No curl in the slim image: the standard library does the probe.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]

# The store must be on the volume, or a container restart forgets every map.
ENTRYPOINT ["slamd"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
