# lidarplace HTTP service, CPU only. Build from the repository root:
#   docker build -f docker/Dockerfile -t lidarplace .
FROM python:3.11-slim-bookworm

# libusb: open3d needs it; curl: the health check. Debian's stable security updates are wanted, so unpinned.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 curl \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 lidarplace
WORKDIR /app

# torch first and pinned to the CPU build: an unpinned torch pulls a multi-GB CUDA build
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY lidarplace lidarplace
COPY scans scans
COPY models models
COPY index index
COPY localisation localisation
COPY evaluation evaluation
COPY training training
COPY service service
COPY clients clients
# EXTRAS="[scale]" adds Ray and the Milvus client (the compose file's "scale" profile); the project itself is
# what is installed, its dependencies' versions bounded in pyproject.toml
ARG EXTRAS=""
# hadolint ignore=DL3013
RUN pip install --no-cache-dir ".${EXTRAS}"

ENV LIDARPLACE_DATA=/data
RUN mkdir /data && chown lidarplace:lidarplace /data
VOLUME ["/data"]

USER 10001
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["curl", "-fsS", "http://127.0.0.1:8000/health"]

CMD ["lidarplace", "serve", "--host", "0.0.0.0", "--port", "8000"]
