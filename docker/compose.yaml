# docker compose -f docker/compose.yaml up --build
services:
  lidarplace:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - lidarplace-data:/data
    environment:
      LIDARPLACE_DATA: /data
      LIDARPLACE_JOB_ROOTS: '["/data/sequences"]'
    restart: unless-stopped

  # `docker compose -f docker/compose.yaml --profile scale up --build`: the service on port 8001 with its build
  # and evaluate jobs encoding on a Ray head (and its workers) and databases of index "milvus" in Milvus
  # standalone (docs/scale.md). The head reads the sequences from the same volume as the service.
  lidarplace-scaled:
    profiles: ["scale"]
    build: &scaled-image
      context: ..
      dockerfile: docker/Dockerfile
      args:
        EXTRAS: "[scale]"
    ports:
      - "127.0.0.1:8001:8000"
    volumes:
      - lidarplace-data:/data
    environment:
      LIDARPLACE_DATA: /data
      LIDARPLACE_JOB_ROOTS: '["/data/sequences"]'
      LIDARPLACE_RAY_ADDRESS: ray://ray-head:10001
      LIDARPLACE_MILVUS_URI: http://milvus:19530
    depends_on:
      milvus:
        condition: service_healthy
      ray-head:
        condition: service_started
    restart: unless-stopped

  ray-head:
    profiles: ["scale"]
    build: *scaled-image
    command: ["ray", "start", "--head", "--port", "6379", "--ray-client-server-port", "10001", "--block"]
    volumes:
      - lidarplace-data:/data
    shm_size: 2gb
    healthcheck:
      disable: true
    restart: unless-stopped

  milvus:
    profiles: ["scale"]
    image: milvusdb/milvus:v2.5.4
    command: ["milvus", "run", "standalone"]
    security_opt:
      - seccomp:unconfined
    environment:
      ETCD_USE_EMBED: "true"
      ETCD_DATA_DIR: /var/lib/milvus/etcd
      ETCD_CONFIG_PATH: /milvus/configs/embedEtcd.yaml
      COMMON_STORAGETYPE: local
    volumes:
      - milvus-data:/var/lib/milvus
      - ./milvus-etcd.yaml:/milvus/configs/embedEtcd.yaml:ro
    healthcheck:
      test: ["CMD", "curl", "-f", "http://localhost:9091/healthz"]
      interval: 30s
      timeout: 20s
      start_period: 90s
      retries: 3
    restart: unless-stopped

volumes:
  lidarplace-data:
  milvus-data:
